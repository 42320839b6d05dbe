"""A minimal service process for lifecycle tests: `python echo_service.py ENDPOINT [STATION]`."""

from __future__ import annotations

import sys

from pydantic import Field

from colonypick.schemas.common import Message
from colonypick.services.common.bus import BusConfig, ServiceError
from colonypick.services.common.config import ServiceConfig
from colonypick.services.common.service import Service, run_service


class Echo(Message):
    text: str = Field(description="text to echo")


def main() -> int:
    endpoint = sys.argv[1]
    station = sys.argv[2] if len(sys.argv) > 2 else "local"
    cfg = ServiceConfig(bus=BusConfig(connect=[endpoint], station=station))

    def handle(req: Echo) -> Echo:
        if req.text == "fail":
            raise ServiceError("busy", "asked to fail")
        return Echo(text=req.text.upper())

    def setup(svc: Service, _cfg: ServiceConfig) -> None:
        svc.info_extra = lambda: {"kind": "echo"}
        svc.serve(svc.keys.endpoint("ik", "echo"), Echo, handle)

    # Registers as "ik" so `colonypick status` sees a known service name.
    return run_service("ik", cfg, setup, ready=lambda _svc, _h: print("READY", flush=True))


if __name__ == "__main__":
    sys.exit(main())
