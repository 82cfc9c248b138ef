"""A cyclictest-like probe of the machine's own wake-up latency, one process per CPU.

Each probe is pinned to one CPU and runs SCHED_FIFO at :data:`PRIORITY` (above the
drivers' real-time children at 20, so that it measures the machine and not our load:
it wakes every ``period`` on an absolute schedule and needs a few microseconds each
time). A wake-up later than ``threshold`` is a stretch in which that CPU could not run
a high-priority thread at all: the hypervisor took the vCPU (steal time), or the kernel
did not preempt what ran there. The soak (bench/bench_soak.py) sets each over-budget
reply of a responder against these stretches.

``python -m bench.machine_latency --cpu N --out FILE``: runs until SIGTERM, then writes
``{"cpu", "sched", "wakeups", "late": [[wall clock s, lateness us], ...]}`` to FILE.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import time
from pathlib import Path

PRIORITY = 30
"""SCHED_FIFO priority of a probe: above the responders (20) and the fakes (10)."""


def run(cpu: int, period_s: float, threshold_s: float, out: Path, keep: int = 10_000) -> None:
    """Probe ``cpu`` until SIGTERM; write the late wake-ups to ``out``."""
    os.sched_setaffinity(0, {cpu})
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(PRIORITY))
        sched = f"SCHED_FIFO:{PRIORITY}"
    except OSError:
        sched = "SCHED_OTHER"
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(True))
    late: list[list[float]] = []
    wakeups = 0
    target = time.monotonic()
    while not stop:
        target += period_s
        left = target - time.monotonic()
        if left > 0:
            time.sleep(left)
        now = time.monotonic()
        wakeups += 1
        lateness = now - target
        if lateness > threshold_s:
            if len(late) < keep:
                late.append([time.time() - lateness, round(lateness * 1e6, 1)])
            target = now  # start again from here: one stretch is one entry
    out.write_text(json.dumps({"cpu": cpu, "sched": sched, "wakeups": wakeups, "late": late}))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cpu", type=int, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--period-ms", type=float, default=1.0)
    parser.add_argument("--threshold-ms", type=float, default=1.0)
    args = parser.parse_args(argv)
    run(args.cpu, args.period_ms / 1000.0, args.threshold_ms / 1000.0, args.out)


if __name__ == "__main__":
    main()
