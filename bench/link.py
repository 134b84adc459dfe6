"""Round-trip time of an encoder read, and of a control cycle's link work, on each link.

Modbus TCP, Modbus RTU over a pty and ASCII over a pty; the cycle's work is timed two ways in
turn, a separate read and command against one cycle transaction (function 23, ``CYC``).

    python bench/link.py [--json] [--reads N] [--in-process]

By default the simulated mount runs in its own process (``xymount simulator``), as real drive
electronics would be on the other end of the link; ``--in-process`` serves it from the same
event loop instead.  Each read is ``Mount.read_encoders()`` through the real driver (request,
reply, CRC check, decoding), timed with ``time.perf_counter_ns``; reported are p50, p99 and
max in microseconds and sustained reads per second.  Target: Modbus TCP p99 < 2 ms on loopback,
so that a 100 Hz control cycle has room.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import select
import signal
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from drivers import open_mount  # noqa: E402
from drivers.base import CommandKind, CycleCommand  # noqa: E402

TRANSPORTS = ("modbus-tcp", "modbus-rtu", "serial")
TARGET_P99_US = 2000.0


def machine() -> dict:
    model = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import pymodbus

    return {"nproc": os.cpu_count(), "cpu": model, "python": platform.python_version(),
            "pymodbus": pymodbus.__version__, "platform": platform.platform(),
            # other work on the machine shows up in p99: record how busy it was
            "loadavg_1min": round(os.getloadavg()[0], 2)}


def start_simulator() -> tuple[subprocess.Popen, dict[str, str]]:
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "simulator", "--modbus-tcp", "127.0.0.1:0",
                             "--modbus-rtu", "pty", "--serial", "pty"],
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)})
    links, pending, deadline = {}, b"", time.monotonic() + 20
    while True:
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            words = line.decode().split()
            if words[:2] == ["simulator:", "ready"]:
                return proc, links
            if len(words) == 4 and words[2] == "on":
                links[words[1]] = words[3]
        ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
        if not ready:
            proc.kill()
            raise SystemExit("the simulator did not start")
        chunk = os.read(proc.stdout.fileno(), 4096)
        if not chunk:
            raise SystemExit("the simulator exited")
        pending += chunk


def url_for(transport: str, address: str) -> str:
    return f"modbus-tcp://{address}" if transport == "modbus-tcp" else f"{transport}://{address}"


async def measure(url: str, reads: int, warmup: int = 100) -> dict:
    mount = open_mount(f"{url}?timeout_s=1&retries=0")
    await mount.connect()
    # Reads alone do not feed the device's watchdog, and a read-only stretch is longer than its
    # timeout: switch it off for the measurement (the benchmark is the only controller).
    await mount.set_watchdog_timeout(0.0)
    try:
        for _ in range(warmup):
            await mount.read_encoders()
        samples = []
        start = time.perf_counter_ns()
        for _ in range(reads):
            t0 = time.perf_counter_ns()
            await mount.read_encoders()
            samples.append(time.perf_counter_ns() - t0)
        total_s = (time.perf_counter_ns() - start) / 1e9
        # What a control cycle does on the link each tick (here: hold still), both ways in turn
        # so that both see the same machine: a read then a command, or one cycle transaction
        # (function 23 / CYC) carrying the command.
        cycles, exchanges = [], []
        reading = await mount.read_encoders()
        hold = CycleCommand(CommandKind.POSITION, reading.l_deg, reading.b_deg)
        for _ in range(min(reads, 1000)):
            t0 = time.perf_counter_ns()
            reading = await mount.read_encoders()
            await mount.command_position(reading.l_deg, reading.b_deg)
            t1 = time.perf_counter_ns()
            cycles.append(t1 - t0)
            if mount.supports_exchange:
                await mount.exchange(hold)
                exchanges.append(time.perf_counter_ns() - t1)
    finally:
        await mount.close()

    def pct(values: list[int], p: float) -> float:
        values = sorted(values)
        return round(values[min(len(values) - 1, int(p / 100.0 * len(values)))] / 1000.0, 1)

    out = {"reads": reads, "p50_us": pct(samples, 50), "p99_us": pct(samples, 99),
           "max_us": round(max(samples) / 1000.0, 1), "reads_per_s": round(reads / total_s),
           "read_command_p50_us": pct(cycles, 50), "read_command_p99_us": pct(cycles, 99)}
    if exchanges:
        out |= {"exchange_p50_us": pct(exchanges, 50), "exchange_p99_us": pct(exchanges, 99),
                "exchange_speedup_p50": round(pct(cycles, 50) / pct(exchanges, 50), 2)}
    return out


async def run_in_process(reads: int) -> dict:
    from simulator.clock import SimClock
    from simulator.device import MountDevice
    from simulator.harness import serve_device

    results = {}
    device = MountDevice(clock=SimClock())
    device.set_watchdog_timeout_s(0.0)
    for transport in TRANSPORTS:
        async with serve_device(device, transport) as link:
            results[transport] = await measure(link.url, reads)
    return results


def markdown(report: dict, reads: int) -> str:
    m = report["machine"]
    rows = "\n".join(f"| {name} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | {r['max_us']:.0f} | {r['reads_per_s']} "
                     f"| {r['read_command_p50_us']:.0f} / {r['read_command_p99_us']:.0f} "
                     f"| {r.get('exchange_p50_us', float('nan')):.0f} / {r.get('exchange_p99_us', float('nan')):.0f} "
                     f"| {r.get('exchange_speedup_p50', float('nan')):.2f} |"
                     for name, r in report["transports"].items())
    met = "met" if report["target"]["met"] else "**not met** in this run"
    return f"""## Link

`python bench/link.py --json` ({reads} timed reads per transport after 100 warm-up reads; one
`read_encoders()` through the real driver: request, reply, block CRC or line checksum, decoding;
simulator in a {report['simulator']}).

Machine: {m['nproc']} cores (`nproc`), {m['cpu']}, Python {m['python']}, pymodbus {m['pymodbus']};
1-minute load average {m['loadavg_1min']} when measured.

| transport | p50 (us) | p99 (us) | max (us) | reads/s | read + command, p50 / p99 (us) | cycle transaction, p50 / p99 (us) | read + command / transaction (p50) |
| --- | --- | --- | --- | --- | --- | --- | --- |
{rows}

"Read + command" is one control cycle's link work with separate requests: `read_encoders()`
then `command_position()`; "cycle transaction" is the same work in one request, `exchange()`
(Modbus function 23, the `CYC` line), timed in turn with it on the same link.

Target Modbus TCP p99 < 2 ms: {met}."""


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--markdown", action="store_true", help="print the 'Link' section of bench/RESULTS.md")
    parser.add_argument("--reads", type=int, default=3000, help="timed reads per transport (default 3000)")
    parser.add_argument("--in-process", action="store_true", help="serve the simulator from this process")
    args = parser.parse_args(argv)
    import logging

    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    if args.in_process:
        results = asyncio.run(run_in_process(args.reads))
        where = "same process and event loop"
    else:
        proc, links = start_simulator()
        try:
            async def all_links():
                return {t: await measure(url_for(t, links[t]), args.reads) for t in TRANSPORTS}
            results = asyncio.run(all_links())
        finally:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=10)
        where = "separate process (xymount simulator)"
    report = {"machine": machine(), "simulator": where, "transports": results,
              "target": {"modbus_tcp_p99_us_below": TARGET_P99_US,
                         "met": results["modbus-tcp"]["p99_us"] < TARGET_P99_US}}
    if args.json:
        print(json.dumps(report, indent=2))
    elif args.markdown:
        print(markdown(report, args.reads))
    else:
        m = report["machine"]
        print(f"{m['cpu']}, {m['nproc']} cores, Python {m['python']}, load {m['loadavg_1min']}; simulator in a {where}")
        for name, r in results.items():
            print(f"{name:11s} p50 {r['p50_us']:8.1f} us   p99 {r['p99_us']:8.1f} us   max {r['max_us']:8.1f} us"
                  f"   {r['reads_per_s']:6d} reads/s   read+command p50 {r['read_command_p50_us']:.0f} us"
                  f" p99 {r['read_command_p99_us']:.0f} us   transaction p50 {r.get('exchange_p50_us', 0):.0f} us"
                  f" p99 {r.get('exchange_p99_us', 0):.0f} us ({r.get('exchange_speedup_p50', 0):.2f}x)")
        print(f"target Modbus TCP p99 < {TARGET_P99_US:g} us: {'met' if report['target']['met'] else 'NOT met'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
