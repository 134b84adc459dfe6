"""A witness of the machine's stalls, for bench/cycle.py: a process on one CPU that wakes every
millisecond and writes down every interval between two wake-ups longer than ``--gap-us``.

A late cycle alone does not say why the controller did not run.  If in the same moment a witness
on another CPU did not run either, the whole machine stood still: on a virtual machine the host
stopped it (or, rarely, the kernel held every CPU), and nothing the service or its scheduling
does can win that time back.  The witness runs on a CPU other than the controller's so that it
never takes the controller's CPU, under SCHED_FIFO where it may (beside busy loops a task of the
fair scheduler can itself wait for a tick), else at nice -10, else as it is; it reports which.

    python bench/stall_witness.py --cpu 0

prints ``ready`` once it watches, runs until a line or the end of its standard input, then
prints one JSON object: the CPU, the scheduling it got, the number of wake-ups, and the gaps as
[start, end] in CLOCK_MONOTONIC seconds (the clock the controller's late cycles are given in).
"""

from __future__ import annotations

import argparse
import json
import os
import select
import sys
import time


def take_scheduling(fifo_priority: int) -> str:
    """SCHED_FIFO at ``fifo_priority``, else nice -10, else nothing; the one it got."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(fifo_priority))
        return f"SCHED_FIFO {fifo_priority}"
    except (OSError, AttributeError):
        pass
    try:
        os.setpriority(os.PRIO_PROCESS, 0, -10)
        return "nice -10"
    except OSError:
        return f"nice {os.getpriority(os.PRIO_PROCESS, 0)}"


def watch(period_s: float, gap_s: float, stop_fd: int) -> tuple[list[list[float]], int]:
    """Wake every ``period_s`` until ``stop_fd`` is readable; the gaps longer than ``gap_s``."""
    gaps: list[list[float]] = []
    wakes = 0
    last = time.monotonic()
    while True:
        ready, _, _ = select.select([stop_fd], [], [], period_s)
        now = time.monotonic()
        wakes += 1
        if now - last > gap_s:
            gaps.append([last, now])
        if ready:
            return gaps, wakes
        last = now


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cpu", type=int, required=True, help="the CPU to watch from")
    parser.add_argument("--period-us", type=float, default=1000.0, help="how often it wakes (default 1000)")
    parser.add_argument("--gap-us", type=float, default=2000.0,
                        help="an interval between wake-ups longer than this is a gap (default 2000)")
    parser.add_argument("--fifo-priority", type=int, default=1,
                        help="its SCHED_FIFO priority where permitted (default 1, below a real-time controller)")
    args = parser.parse_args(argv)
    if args.period_us <= 0 or args.gap_us <= args.period_us:
        parser.error("--period-us must be positive and --gap-us longer than it")
    os.sched_setaffinity(0, {args.cpu})
    scheduling = take_scheduling(args.fifo_priority)
    start = time.monotonic()
    print("ready", flush=True)
    gaps, wakes = watch(args.period_us * 1e-6, args.gap_us * 1e-6, sys.stdin.fileno())
    print(json.dumps({"cpu": args.cpu, "scheduling": scheduling, "period_us": args.period_us,
                      "gap_us": args.gap_us, "start_monotonic_s": start, "end_monotonic_s": time.monotonic(),
                      "wakes": wakes, "gaps": gaps}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
