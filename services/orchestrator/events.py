"""The orchestrator's lifecycle events: one emitter that stamps, logs and publishes them.

Event names are `<service or subject>.<verb>.<started|completed|failed|recovered>` (e.g.
`arm.move.started`, `pick.colony.failed`); the service publishes them on orchestrator/events.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from typing import Any

from colonypick.schemas.orchestrator import Event, State

logger = logging.getLogger(__name__)


class Emitter:
    """Turns `emit(name, **details)` into an `Event` of the current run and state.

    Args:
        publish: called with every event (None: events are only logged).
        context: the current `(run_id, state)`, asked at each event.
    """

    def __init__(
        self,
        publish: Callable[[Event], None] | None,
        context: Callable[[], tuple[str | None, State]],
    ) -> None:
        self._publish = publish
        self._context = context

    def emit(self, event: str, **details: Any) -> None:
        """Log and publish `event`; a publisher that fails is logged, never raised."""
        run_id, state = self._context()
        ev = Event(stamp=time.time(), run_id=run_id, event=event, state=state, details=details)
        log = logger.warning if event.endswith(".failed") else logger.info
        log("%s %s", event, details or "")
        if self._publish is not None:
            try:
                self._publish(ev)
            except Exception:
                logger.exception("could not publish %s", event)
