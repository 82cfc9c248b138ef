"""Counters a fake publishes for its supervisor (``--stats FILE`` of ``calibd fake``).

A fake rewrites the file atomically (write, then rename) about twice a second and once
more when it exits, so a reader always sees a whole JSON document, also after the fake
was killed. SIGTERM is turned into ``SystemExit`` so that the final write happens.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

PERIOD_S = 0.5
"""Seconds between two rewrites of the stats file."""


def write_stats(path: str | os.PathLike, payload: dict) -> None:
    """Replace ``path`` with ``payload`` as JSON (atomic on POSIX)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(json.dumps(payload, default=str))
    tmp.replace(path)


def exit_on_sigterm() -> None:
    """Make SIGTERM raise ``SystemExit(0)`` in the main thread (finally blocks run)."""

    def handler(signum: int, _frame: object) -> None:
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, handler)


class ReplyDelays:
    """Delays of the replies a fake judged: the reply's kernel receive stamp minus the
    stamp the fake took at ``sendto`` of the telegram it answers (both CLOCK_REALTIME;
    microseconds in the output).

    Keeps the largest delay and the first ``keep`` late ones with their times, so a late
    reply counted by the fake can be set against the driver's own reply latency
    (``RtHost.latency()``) and its moment against the run's log.
    """

    def __init__(self, keep: int = 32):
        self.keep = keep
        self.max_us = 0.0
        self.late: list[tuple[float, float]] = []  # (delay us, receive stamp s since epoch)

    def add(self, delay_ns: int, stamp_ns: int, late: bool) -> None:
        """Record one judged reply."""
        us = delay_ns / 1000.0
        self.max_us = max(self.max_us, us)
        if late and len(self.late) < self.keep:
            self.late.append((round(us, 1), stamp_ns / 1e9))

    def as_dict(self) -> dict:
        return {"max_us": round(self.max_us, 1), "late": [list(x) for x in self.late]}
