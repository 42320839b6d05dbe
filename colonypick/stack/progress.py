"""The run's progress bar on stderr (`colonypick run`, `colonypick demo`)."""

from __future__ import annotations

import sys
from typing import Any

from colonypick.schemas.orchestrator import StatusReply


class RunProgress:
    """A tqdm bar of picked + failed colonies over the pickable ones; pass it as `on_status`.

    Use it as a context manager so the bar is closed (and its last line kept) however the wait
    ends.
    """

    def __init__(self) -> None:
        """Draw an empty bar on stderr."""
        from tqdm import tqdm

        self._bar: Any = tqdm(
            total=0, unit="colony", desc="picking", file=sys.stderr, leave=True, mininterval=0.5
        )

    def __call__(self, st: StatusReply) -> None:
        """Show one status of the run."""
        bar = self._bar
        bar.total = st.counts.pickable
        bar.n = st.counts.picked + st.counts.failed
        bar.set_postfix_str(
            f"{st.state} colony={st.current_colony} failed={st.counts.failed}"
            + (f" ({st.reason})" if st.state in ("PAUSED", "FAULT") else ""),
            refresh=False,
        )
        bar.refresh()

    def close(self) -> None:
        """Close the bar."""
        self._bar.close()

    def __enter__(self) -> RunProgress:
        """The bar itself."""
        return self

    def __exit__(self, *_exc: object) -> None:
        """Close the bar."""
        self.close()
