"""Benchmark of the command cycle as users run it: ``xymount serve --simulator``, under load.

    python bench/cycle.py [--json] [--duration 18] [--scenarios baseline,a,b,c,d] [--repeat 1]

Starts ``python -m service.cli serve --simulator`` exactly as the README does (plus ``--port 0``,
free ports for Alpaca and INDI, and a temporary ``--data-dir``): three processes, the API, the controller and the simulated
drive.  It stores and activates a ``basic``-sized pointing model, tracks a star high in the sky
and, after a warm-up, measures each scenario for ``--duration`` seconds at 100 Hz:

* ``baseline``: nothing beside it (the same-run baseline);
* ``a``: two status flooders, each a process sending ``GET /api/v1/status`` back to back over
  one keep-alive connection (their achieved request rate is reported);
* ``b``: a loop of ``POST /diagnose`` of ``examples/xy_flexure_run.csv`` and ``POST /fit`` of
  20,000 points, one after the other;
* ``c``: a and b together;
* ``d``: two busy-loop processes saturating both cores, once with ordinary scheduling and once
  with ``cycle.realtime_priority`` (a second ``serve`` with that configuration);
* ``c-default-slice``: c again, on a ``serve`` whose controller keeps the kernel's default
  scheduler slice (``cycle.slice_us: null``): what the short slice of the default buys;
* ``c-realtime``: c with ``cycle.realtime_priority``, to tell the scheduler's part of c's
  lateness from the kernel's own;
* ``c-api-nice-5``: c again, on a ``serve`` whose API process steps back to nice 5 after
  starting its children (``api.nice: 5``) instead of staying at the ordinary 0: what that buys;
* ``c-analysis-threads-cores``: c again, on a ``serve`` whose analyses may use one linear
  algebra (BLAS) thread per core (``api.analysis_blas_threads``), the library's own default,
  instead of one: what holding the analyses to one thread buys;
* ``baseline-spin``, ``c-spin``, ``d-spin``: baseline, c and d (real time, two busy loops) with
  the cycle woken 300 us before each tick, polling the clock up to it (``cycle.spin_us``; off by
  default);
* ``a-controller-nice-0``, ``c-controller-nice-0``, ``d-ordinary-controller-nice-0``: a, c and d
  without real time again, on a ``serve`` whose controller stays at nice 0 (``cycle.nice: 0``)
  instead of the default -10: what the controller's weight buys (it needs root or CAP_SYS_NICE;
  without them both are at nice 0);
* ``c-analysis-in-api``, ``c-analysis-nice-10``: c again, with the analyses in threads of the API
  process (``api.analysis_workers: 0``) instead of their worker process, and in the worker process
  at nice 10 (``api.analysis_nice``) instead of the ordinary 0;
* ``baseline-cpu-latency-0``, ``c-cpu-latency-0``: baseline and c on a ``serve`` whose
  controller holds the CPUs' wake-up latency at 0 (``cycle.cpu_wakeup_latency_us``, root only):
  idle CPUs poll instead of sleeping, or in a virtual machine being halted.

The cycle's numbers come from the service itself: ``GET /metrics`` before and after the window
(the lateness histogram and the counters, so every cycle of the window counts, and none from
before it) and ``GET /status`` for the state.  Lateness p99 is read from the histogram's buckets
(interpolated within a bucket; the share of cycles later than 500 us is exact).  Machine facts
and the load average are printed with the numbers: the machine may be shared.

Each run also reports the CPU time per cycle of the controller, the simulated drive and the API
(its analysis workers included), from the processes' own accounting in ``/proc``: how much of a
core each needs at 100 Hz, and so the headroom for a faster cycle.  On a virtual machine it also
reports the host's steal (``/proc/stat``): the share of the window in which the host ran
something else while a virtual CPU had work, which no setting inside the machine can win back.

A virtual machine's host can also stop the whole machine for 8-25 ms, and the guest does not
count that as steal.  So each run has a stall witness (``bench/stall_witness.py``) on every
CPU but the controller's: a process that wakes every millisecond (under SCHED_FIFO where it may,
below a real-time controller) and notes every gap of more than 2 ms between its wake-ups.  Each
cycle later than 500 us, or after missed ticks, comes from ``GET /api/v1/late-cycles`` with the
time it was due; one during which every witness was in a gap waited for the machine, not for
its CPU.  A run reports how many of its late cycles and missed ticks came in such stalls, how
much of the window the witnesses were in gaps (about the share of late cycles that chance alone
would put there), and whether it met the targets apart from the stalls.  ``--no-witness`` runs
without them.
``--repeat N`` measures every scenario N times, each round on serves started afresh (with the
controller at nice 0 one serve's runs could all be late and the next serve's all on time), and summarises each: all its p99
values, their median and in how many runs the targets were met (0 missed ticks, 0 link errors,
no FAULT, p99 <= 500 us, and for a at least 1,000 status requests/s).  Under load one 18 s window
differs from the next about as much as the configurations differ from each other, so one run of
a scenario says little.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import re
import signal
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

FLOODER = textwrap.dedent("""
    import http.client, json, socket, sys, time
    host, port, duration = sys.argv[1], int(sys.argv[2]), float(sys.argv[3])
    c = http.client.HTTPConnection(host, port, timeout=10)
    c.connect()
    c.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    print("ready", flush=True)
    sys.stdin.readline()
    n = errors = 0
    start = time.monotonic()
    while time.monotonic() - start < duration:
        c.request("GET", "/api/v1/status")
        r = c.getresponse()
        r.read()
        errors += r.status != 200
        n += 1
    print(json.dumps({"requests": n, "errors": errors, "rps": n / (time.monotonic() - start)}), flush=True)
""")

WORKBENCH = textwrap.dedent("""
    import json, sys, time, httpx
    url, token, duration, diagnose_csv, fit_csv = sys.argv[1:6]
    diagnose_body, fit_body = open(diagnose_csv, "rb").read(), open(fit_csv, "rb").read()
    headers = {"Authorization": "Bearer " + token, "content-type": "text/csv"}
    calls = {"diagnose": 0, "fit": 0, "errors": 0}
    with httpx.Client(base_url=url + "/api/v1", headers=headers, timeout=300) as http:
        print("ready", flush=True)
        sys.stdin.readline()
        start = time.monotonic()
        while time.monotonic() - start < float(duration):
            for name, body, params in (("diagnose", diagnose_body, {"preset": "basic"}),
                                       ("fit", fit_body, {"preset": "basic"})):
                r = http.post("/" + name, content=body, params=params)
                calls[name] += 1
                calls["errors"] += r.status_code != 200
    print(json.dumps(calls), flush=True)
""")

BUSY = "while 1: pass"


def machine_facts() -> dict:
    facts = {"python": platform.python_version(), "platform": platform.platform(), "cpus": os.cpu_count()}
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                facts["cpu"] = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    facts["can_realtime"] = _can_realtime()
    return facts


def _can_realtime() -> bool:
    out = subprocess.run([sys.executable, "-c", "import os; os.sched_setscheduler(0, os.SCHED_FIFO, "
                          "os.sched_param(1))"], capture_output=True)
    return out.returncode == 0


def load_average() -> float:
    return os.getloadavg()[0]


class Serve:
    """``xymount serve --simulator`` in a child process; its URL and token from what it prints."""

    def __init__(self, data_dir: Path, config: dict | None = None) -> None:
        # Alpaca and INDI run too, as for users, on free ports (the machine may be shared).
        cmd = [sys.executable, "-m", "service.cli", "serve", "--simulator", "--port", "0",
               "--data-dir", str(data_dir), "--log-level", "warning", "--alpaca-port", "0",
               "--alpaca-discovery-port", "0", "--indi-port", "0"]
        if config is not None:
            path = data_dir.parent / f"{data_dir.name}-config.json"
            path.write_text(json.dumps(config))
            cmd += ["--config", str(path)]
        env = {k: v for k, v in os.environ.items() if k != "XYMOUNT_TOKEN"}
        env["PYTHONPATH"] = str(REPO)
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True, env=env,
                                     cwd=REPO)
        self.url = self.token = None
        self.children: list[int] = []  # the simulated drive's and the controller's process ids
        for line in self.proc.stdout:
            child = re.search(r"\(process (\d+),|controller process (\d+) ", line)
            if child:
                self.children.append(int(child.group(1) or child.group(2)))
            found = re.search(r"serving (http://\S+)/api/v1", line)
            if found:
                self.url = found.group(1)
            if line.startswith("xymount: token "):
                self.token = line.split()[2]
                break
        if self.url is None or self.token is None:
            raise SystemExit("xymount serve --simulator did not start")

    def api_client(self):
        """An HTTP client for ``/api/v1`` with the service's token."""
        import httpx

        return httpx.Client(base_url=self.url + "/api/v1", timeout=30,
                            headers={"Authorization": f"Bearer {self.token}"})

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5)
            for pid in self.children:  # serve had no chance to stop them
                try:
                    os.kill(pid, signal.SIGTERM)
                except ProcessLookupError:
                    pass
        self.proc.stdout.close()


def _stat_fields(path: str) -> list[str]:
    """The fields of a /proc .../stat file after the command name (which may hold spaces)."""
    return Path(path).read_text().rsplit(")", 1)[1].split()


def _process_cpu_s(pid: int) -> float:
    """CPU time (user and system) used so far by every thread of one process; 0 once it is gone."""
    total = 0
    try:
        tasks = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return 0.0
    for tid in tasks:
        try:
            fields = _stat_fields(f"/proc/{pid}/task/{tid}/stat")
        except OSError:  # the thread ended meanwhile
            continue
        total += int(fields[11]) + int(fields[12])  # utime, stime in clock ticks
    return total / os.sysconf("SC_CLK_TCK")


def _descendants(pid: int) -> list[int]:
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                parent = int(_stat_fields(f"/proc/{entry}/stat")[1])
            except OSError:
                continue
            children.setdefault(parent, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def cpu_times(serve: Serve) -> dict:
    """CPU seconds used so far by the controller, the simulated drive and the API (with its
    analysis workers), read from /proc; empty where /proc is not Linux's."""
    if not Path("/proc/self/task").is_dir() or len(serve.children) < 2:
        return {}
    drive, controller = serve.children[:2]
    api = [serve.proc.pid] + [p for p in _descendants(serve.proc.pid) if p not in (drive, controller)]
    return {"controller": _process_cpu_s(controller), "drive": _process_cpu_s(drive),
            "api": sum(_process_cpu_s(p) for p in api)}


def machine_steal() -> tuple[int, int] | None:
    """(steal, total) clock ticks of all CPUs so far, from /proc/stat; None where it is not Linux's.

    Steal is the time a virtual machine's host ran something else while one of its virtual CPUs
    had work: a cycle due then waits for the host, whatever the scheduler inside decides.
    """
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
    except OSError:
        return None
    if fields[0] != "cpu" or len(fields) < 9:
        return None
    ticks = [int(x) for x in fields[1:9]]  # user nice system idle iowait irq softirq steal
    return ticks[7], sum(ticks)


def scrape(http) -> dict:
    """The lateness histogram (cumulative bucket counts by upper bound) and the counters."""
    text = http.get("/metrics").text
    buckets, counters = {}, {}
    for line in text.splitlines():
        found = re.match(r'xymount_cycle_lateness_seconds_bucket\{le="([^"]+)"\} (\S+)', line)
        if found:
            buckets[float(found.group(1))] = float(found.group(2))
            continue
        found = re.match(r"xymount_(cycles|missed_ticks|overruns|link_errors|extrapolated_readings)_total (\S+)", line)
        if found:
            counters[found.group(1)] = float(found.group(2))
    return {"buckets": buckets, "counters": counters}


def window(before: dict, after: dict) -> dict:
    bounds = sorted(after["buckets"])
    counts = [after["buckets"][b] - before["buckets"].get(b, 0.0) for b in bounds]
    total = counts[-1]
    out = {k: after["counters"].get(k, 0.0) - before["counters"].get(k, 0.0) for k in after["counters"]}
    out["lateness_cycles"] = total
    if total <= 0:
        return out
    le_500 = counts[bounds.index(500e-6)]
    out["share_later_than_500_us"] = 1.0 - le_500 / total
    target = 0.99 * total
    prev_bound, prev_count = 0.0, 0.0
    for bound, count in zip(bounds, counts):
        if count >= target:
            if bound == float("inf"):
                out["lateness_p99_us"] = None  # above the last bucket
            else:
                frac = (target - prev_count) / max(count - prev_count, 1e-12)
                out["lateness_p99_us"] = 1e6 * (prev_bound + frac * (bound - prev_bound))
            break
        prev_bound, prev_count = bound, count
    return out


# --- the machine's stalls ----------------------------------------------------------------------
#: A late cycle is put down to a stall of the whole machine when every witness had a gap from at
#: most this long after the cycle (or its first missed tick) was due to at least this long before
#: it started: the witnesses wake every millisecond, so their gaps begin up to one period early
#: and end up to one period (and their own wake-up) late.
STALL_SLACK_S = 1.5e-3
#: at most this many late cycles, and witness gaps, are listed in a run's JSON
LATE_CYCLES_LISTED = 300


def witness_cpus(process: dict) -> list[int]:
    """The CPUs to watch from: every CPU but the controller's where it has one of its own; every
    CPU under real time (a real-time controller takes its CPU from a witness, not the other way
    round); none for an ordinary controller on no fixed CPU (a witness would compete with it)."""
    cpus = sorted(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else []
    if process.get("cpu") is not None:
        return [c for c in cpus if c != process["cpu"]]
    return cpus if process.get("realtime_priority") else []


def start_witnesses(cpus: list[int]) -> list[subprocess.Popen]:
    """A witness on each of ``cpus``, each watching when this returns."""
    witnesses = [subprocess.Popen([sys.executable, str(REPO / "bench" / "stall_witness.py"), "--cpu", str(cpu)],
                                  stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True) for cpu in cpus]
    for w in witnesses:
        if w.stdout.readline().strip() != "ready":
            for other in witnesses:
                other.kill()
                other.wait()
            raise RuntimeError("a stall witness did not start (bench/stall_witness.py)")
    return witnesses


def stop_witnesses(witnesses: list[subprocess.Popen]) -> list[dict]:
    reports = []
    for w in witnesses:
        out, _ = w.communicate("stop\n", timeout=30)
        reports.append(json.loads(out.strip().splitlines()[-1]))
    return reports


def in_stall(cycle: dict, reports: list[dict], period_s: float) -> bool:
    """Did every witness have a gap while this late cycle waited (see STALL_SLACK_S)?"""
    first_due = cycle["due_monotonic_s"] - cycle["missed_ticks"] * period_s
    started = cycle["due_monotonic_s"] + 1e-6 * cycle["lateness_us"]
    return bool(reports) and all(
        any(start <= first_due + STALL_SLACK_S and end >= started - STALL_SLACK_S for start, end in r["gaps"])
        for r in reports)


def stall_attribution(late: list[dict], reports: list[dict], window_s: float, cycles: float,
                      period_s: float = 0.01) -> dict:
    """The late cycles of a run beside the witnesses' gaps: how many came in stalls of the whole
    machine, and the run's numbers without them."""
    flags = [in_stall(c, reports, period_s) for c in late]
    stalled = [c for c, flag in zip(late, flags) if flag]
    later = [c for c in late if c["lateness_us"] > 500.0]
    later_stalled = [c for c in stalled if c["lateness_us"] > 500.0]
    gap_s = [sum(end - start for start, end in r["gaps"]) for r in reports]
    out = {"witness_cpus": [r["cpu"] for r in reports], "witness_scheduling": sorted({r["scheduling"] for r in reports}),
           "witness_gaps": sum(len(r["gaps"]) for r in reports),
           # the share of the window some witness was in a gap: chance alone puts about this share
           # of late cycles (at most) in "stalls"
           "witness_gap_share": max(gap_s) / window_s if gap_s and window_s > 0 else None,
           "longest_witness_gap_ms": max((1e3 * (e - s) for r in reports for s, e in r["gaps"]), default=0.0),
           "late_cycles_listed": len(late), "later_than_500_us": len(later),
           "later_than_500_us_in_stalls": len(later_stalled),
           "missed_ticks_in_stalls": sum(c["missed_ticks"] for c in stalled)}
    if cycles:
        out["share_later_than_500_us_apart_from_stalls"] = (len(later) - len(later_stalled)) / cycles
    # Each late cycle of the run (the first LATE_CYCLES_LISTED), for a look at when they came.
    out["late_cycles"] = [{"due_monotonic_s": c["due_monotonic_s"], "lateness_us": round(c["lateness_us"]),
                           "missed_ticks": c["missed_ticks"], "in_stall": flag}
                          for c, flag in zip(late[:LATE_CYCLES_LISTED], flags)]
    out["witness_gaps_ms"] = [[round(s, 4), round(1e3 * (e - s), 1)] for r in reports for s, e in r["gaps"]][:LATE_CYCLES_LISTED]
    return out


def fit_csv(path: Path, n: int = 20000) -> Path:
    from service.pointing.observations import write_csv
    from simulator.config import SimulatorConfig
    from tests.helpers import simulated_run

    path.write_text(write_csv(simulated_run(SimulatorConfig().errors, n=n, noise_arcsec=1.0, seed=9)))
    return path


def track_a_star(http, model: bool = True) -> None:
    body = {"name": "bench basic", "activate": True, "terms": [
        {"code": c, "value_arcsec": v} for c, v in
        [("IL", 12.0), ("IB", -8.0), ("C", 5.0), ("NP", 3.0), ("ME", 20.0), ("MA", -15.0),
         ("HLSL1", 2.0), ("HLCL1", -1.0), ("HBSB1", 1.5), ("HBCB1", 0.5)]]}
    if model:
        http.post("/models", json=body).raise_for_status()
    from service.config import SIMULATOR_SITE, SiteConfig
    from service.control.targets import Sidereal

    site = SiteConfig(**SIMULATOR_SITE)
    utc = time.time()
    star = next(s for s in (Sidereal(float(ra), 30.0, site, name="bench star") for ra in range(0, 360, 3))
                if s.observed(utc).el_deg > 60.0)
    http.post("/track", json={"ra_deg": star.ra_deg, "dec_deg": star.dec_deg, "name": "bench star"}).raise_for_status()
    deadline = time.monotonic() + 90.0
    while http.get("/status").json()["state"] != "TRACKING":
        if time.monotonic() > deadline:
            raise SystemExit("the mount did not reach the star within 90 s")
        time.sleep(0.1)


def start_helpers(kind: str, serve: Serve, duration_s: float, files: dict) -> list[subprocess.Popen]:
    host, port = serve.url.removeprefix("http://").rsplit(":", 1)
    procs = []
    if kind in ("a", "c"):
        for _ in range(2):
            procs.append(subprocess.Popen([sys.executable, "-c", FLOODER, host, port, str(duration_s)],
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
    if kind in ("b", "c"):
        procs.append(subprocess.Popen([sys.executable, "-c", WORKBENCH, serve.url, serve.token, str(duration_s),
                                       str(files["diagnose"]), str(files["fit"])],
                                      stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True))
    for p in procs:
        assert p.stdout.readline().strip() == "ready"
    return procs


def measure(serve: Serve, kind: str, duration_s: float, files: dict, busy: bool = False,
            witness: bool = True) -> dict:
    import httpx

    with httpx.Client(base_url=serve.url, timeout=30) as root:
        # What the controller's tuning achieved (set once, when it started).
        process = (root.get("/api/v1/status").json().get("controller") or {}).get("process", {})
        witnesses = start_witnesses(witness_cpus(process)) if witness else []
        helpers = start_helpers(kind, serve, duration_s, files)
        busy_loops = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)] if busy else []
        reports = []
        try:
            time.sleep(1.0 if busy else 0.0)  # the busy loops at full speed first
            start_mono = time.monotonic()
            before = scrape(root)
            cpu_before, steal_before = cpu_times(serve), machine_steal()
            for p in helpers:
                p.stdin.write("go\n")
                p.stdin.flush()
            load_before = load_average()
            start = time.monotonic()
            faulted = False
            while time.monotonic() - start < duration_s:
                time.sleep(0.5)
                state = root.get("/api/v1/status").json()["state"]
                faulted = faulted or state == "FAULT"
            after = scrape(root)
            end_mono = time.monotonic()
            cpu_after, steal_after = cpu_times(serve), machine_steal()
            status = root.get("/api/v1/status").json()
            late = [c for c in root.get("/api/v1/late-cycles", params={"since_monotonic_s": start_mono}).json()["cycles"]
                    if c["due_monotonic_s"] <= end_mono]
            results = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in helpers]
        finally:
            for p in busy_loops:
                p.kill()
                p.wait()
            if witnesses:
                reports = stop_witnesses(witnesses)
    out = window(before, after)
    if witnesses:
        out |= stall_attribution(late, reports, end_mono - start_mono, out.get("cycles", 0.0),
                                 1.0 / status["cycle"]["rate_hz"])
    if out.get("cycles"):
        # CPU time per cycle, the processes' own accounting (it includes the kernel's work on
        # their behalf: a socket write that wakes the other end is most of a cycle's cost here).
        for name, spent in cpu_after.items():
            out[f"{name}_cpu_us_per_cycle"] = 1e6 * (spent - cpu_before[name]) / out["cycles"]
    if steal_before and steal_after and steal_after[1] > steal_before[1]:
        out["steal_share"] = (steal_after[0] - steal_before[0]) / (steal_after[1] - steal_before[1])
    out |= {"scenario": kind, "busy_loops": busy, "state_at_end": status["state"], "fault_seen": faulted,
            "fault_reason": status["fault"], "load_average_1min": max(load_before, load_average()),
            **{key: process.get(key) for key in ("realtime_priority", "slice_us", "nice", "spin_us",
                                                 "cpu_wakeup_latency_us")},
            "one_transaction": status["link"].get("one_transaction")}
    flooders = [r for r in results if "rps" in r]
    if flooders:
        out["status_rps"] = sum(r["rps"] for r in flooders)
        out["status_errors"] = sum(r["errors"] for r in flooders)
    workbench = [r for r in results if "fit" in r]
    if workbench:
        out["workbench_calls"] = workbench[0]
    return out


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    parser.add_argument("--duration", type=float, default=18.0, help="seconds measured per scenario (default 18)")
    parser.add_argument("--scenarios", default="baseline,a,b,c,d", help="which to run (default all)")
    parser.add_argument("--realtime-priority", type=int, default=20, help="cycle.realtime_priority for d")
    parser.add_argument("--no-compare-slice", dest="compare_slice", action="store_false",
                        help="skip c-default-slice: c again with the kernel's default scheduler slice")
    parser.add_argument("--no-compare-nice", dest="compare_nice", action="store_false",
                        help="skip c-api-nice-5: c again with the API process at nice 5 (api.nice)")
    parser.add_argument("--no-compare-analysis-threads", dest="compare_analysis_threads", action="store_false",
                        help="skip c-analysis-threads-cores: c again with one BLAS thread per core for the analyses")
    parser.add_argument("--no-compare-spin", dest="compare_spin", action="store_false",
                        help="skip baseline-spin, c-spin and d-spin: baseline, c and d (real time) with the "
                             "early wake-up (cycle.spin_us 300)")
    parser.add_argument("--no-compare-analysis-process", dest="compare_analysis_process", action="store_false",
                        help="skip c-analysis-in-api and c-analysis-nice-10: c again with the analyses in threads "
                             "of the API process, and in their worker process at nice 10")
    parser.add_argument("--no-compare-latency", dest="compare_latency", action="store_false",
                        help="skip baseline and c again with cycle.cpu_wakeup_latency_us 0 (needs root)")
    parser.add_argument("--no-compare-cpus", dest="compare_cpus", action="store_false",
                        help="skip c-any-cpu: c again with the controller and the analysis workers on any CPU "
                             "(cycle.cpu and api.analysis_cpus none)")
    parser.add_argument("--no-compare-controller-nice", dest="compare_controller_nice", action="store_false",
                        help="skip a-, c- and d-ordinary-controller-nice-0: those scenarios again with the "
                             "controller at nice 0 (cycle.nice) instead of the default -10")
    parser.add_argument("--no-witness", dest="witness", action="store_false",
                        help="run without the stall witnesses (bench/stall_witness.py), which tell a late "
                             "cycle that waited for the machine from one that waited for its CPU")
    parser.add_argument("--repeat", type=int, default=1,
                        help="measure every scenario this many times, each round on serves started afresh "
                             "(default 1): one 18 s window under load varies from the next about as much as "
                             "the configurations differ, and one serve from the next more")
    args = parser.parse_args(argv)
    if args.repeat < 1:
        parser.error("--repeat must be at least 1")
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    kinds = args.scenarios.split(",")
    runs = []
    with tempfile.TemporaryDirectory(prefix="xymount-bench-") as tmp:
        tmp = Path(tmp)
        files = {"diagnose": REPO / "examples" / "xy_flexure_run.csv", "fit": fit_csv(tmp / "fit-20000.csv")}
        from service.config import SIMULATOR_SITE

        plan = build_plan(kinds, args)
        serve, serve_config = None, None
        try:
            # Each round of the plan on serves of its own: with the controller at nice 0, whether
            # the cycle waited for the scheduler's tick was decided once per serve (every run of one
            # serve at 4 ms, every run of the next at 0.2 ms: docs/service.md, "The controller's
            # weight"), so repeats on one serve would not be independent samples.
            for repeat in range(args.repeat):
                for kind, load, overrides in plan:
                    if serve is None or overrides != serve_config:
                        if serve is not None:
                            serve.stop()
                        serve_config = overrides
                        config = None if overrides is None else {"site": SIMULATOR_SITE, **overrides}
                        serve = Serve(tmp / f"data-{kind}-{repeat}", config)
                        with serve.api_client() as http:
                            track_a_star(http)
                        time.sleep(2.0)  # warm-up
                    restart_tracking_after_fault(serve)  # each measurement starts tracking
                    result = measure(serve, "none" if load in ("baseline", "d") else load, args.duration, files,
                                     busy=load == "d", witness=args.witness)
                    result["scenario"] = kind
                    result["repeat"] = repeat
                    result["configuration"] = overrides or {}
                    result["met_targets"] = met_targets(result)
                    if "later_than_500_us_in_stalls" in result:
                        result["met_targets_apart_from_stalls"] = met_targets(result, apart_from_stalls=True)
                    runs.append(result)
                    if not args.json:
                        print(describe(kind, result), flush=True)
                if serve is not None:  # the next round starts every serve afresh
                    serve.stop()
                    serve, serve_config = None, None
        finally:  # never leave the service (and its controller and drive) running
            if serve is not None:
                serve.stop()
    report = {"machine": machine_facts(), "rate_hz": 100.0, "duration_s": args.duration, "repeat": args.repeat,
              "runs": runs}
    if args.repeat > 1:
        report["summary"] = summarise(runs)
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        for kind, line in report.get("summary", {}).items():
            print(f"{kind:10s} over {line['runs']} runs: lateness p99 {line['lateness_p99_us']} us "
                  f"(median {line['median_p99_us']}), targets met in {line['met']} of {line['runs']}"
                  + (f", apart from stalls of the whole machine in {line['met_apart_from_stalls']}"
                     if "met_apart_from_stalls" in line else ""))
        print(json.dumps(report["machine"]))
    return 0


def build_plan(kinds: list[str], args) -> list[tuple[str, str, dict | None]]:
    """The runs of one round: (name, load, configuration sections or None for the defaults).

    Runs with a configuration of their own get a serve of their own, started after the default one's.
    """
    plan = [(k, k, None) for k in kinds if k in ("baseline", "a", "b", "c")]
    if "d" in kinds:
        plan += [("d-ordinary", "d", None), ("d", "d", {"cycle": {"realtime_priority": args.realtime_priority}})]
    if "c" in kinds:
        # c under real-time scheduling: what is left is the kernel's own (sections it does
        # not preempt, the host's scheduling of the virtual CPUs), not the scheduler policy.
        plan += [("c-realtime", "c", {"cycle": {"realtime_priority": args.realtime_priority}})]
    if args.compare_controller_nice:
        # The controller at the ordinary nice 0 instead of the default -10 (cycle.nice).
        plan += [(f"{name}-controller-nice-0", load, {"cycle": {"nice": 0}})
                 for name, load in (("a", "a"), ("c", "c"), ("d-ordinary", "d")) if load in kinds]
    if "c" in kinds and args.compare_cpus:
        # Where the processes run: by default the controller on a CPU of its own choosing
        # and the analysis workers on the others; here, as before, every process anywhere.
        plan += [("c-any-cpu", "c", {"cycle": {"cpu": None}, "api": {"analysis_cpus": None}})]
    if "c" in kinds and args.compare_slice:
        plan += [("c-default-slice", "c", {"cycle": {"slice_us": None}})]
    if "c" in kinds and args.compare_nice:
        # The API process stepping back for the cycle (the default keeps it at nice 0).
        plan += [("c-api-nice-5", "c", {"api": {"nice": 5}})]
    if "c" in kinds and args.compare_analysis_threads:
        # The linear algebra library's own choice: one thread per core, spinning between calls.
        plan += [("c-analysis-threads-cores", "c", {"api": {"analysis_blas_threads": os.cpu_count() or 1}})]
    if "c" in kinds and args.compare_spin:
        # The early wake-up (cycle.spin_us, off by default): on a machine doing nothing
        # else, under load, and under real time with two busy loops.
        spin = {"cycle": {"spin_us": 300}}
        plan += [("baseline-spin", "baseline", spin), ("c-spin", "c", spin),
                 ("d-spin", "d", {"cycle": {"realtime_priority": args.realtime_priority, "spin_us": 300}})]
    if "c" in kinds and args.compare_analysis_process:
        # Where the analyses run: in threads of the API process (as before the worker
        # processes), and in the worker process at a higher nice value.
        plan += [("c-analysis-in-api", "c", {"api": {"analysis_workers": 0}}),
                 ("c-analysis-nice-10", "c", {"api": {"analysis_nice": 10}})]
    if args.compare_latency:
        held = {"cycle": {"cpu_wakeup_latency_us": 0}}
        plan += [(f"{k}-cpu-latency-0", k, held) for k in ("baseline", "c") if k in kinds]
    return plan


def restart_tracking_after_fault(serve: Serve) -> None:
    """If the mount is in FAULT (the last measurement ended there), reset it and track the star again."""
    with serve.api_client() as http:
        if http.get("/status").json()["state"] == "FAULT":
            http.post("/reset").raise_for_status()
            track_a_star(http, model=False)
            time.sleep(2.0)


def met_targets(result: dict, apart_from_stalls: bool = False) -> bool:
    """The issue's targets at 100 Hz: 0 missed ticks, 0 link errors, no FAULT, lateness p99 <= 500 us
    (and for a, at least 1,000 status requests/s).  ``apart_from_stalls``: with the late cycles and
    missed ticks that came in stalls of the whole machine left out (p99 <= 500 us is then "at most
    1 % of the other cycles later than 500 us")."""
    if apart_from_stalls:
        missed = result.get("missed_ticks", 0) - result.get("missed_ticks_in_stalls", 0)
        on_time = result.get("share_later_than_500_us_apart_from_stalls", 1.0) <= 0.01
    else:
        missed = result.get("missed_ticks")
        on_time = result.get("lateness_p99_us") is not None and result["lateness_p99_us"] <= 500.0
    ok = on_time and not missed and not result.get("link_errors") and not result.get("fault_seen")
    if result.get("scenario") == "a":
        ok = ok and result.get("status_rps", 0.0) >= 1000.0
    return bool(ok)


def describe(kind: str, result: dict) -> str:
    p99 = result.get("lateness_p99_us")
    cpu = [f"{name} {result[f'{name}_cpu_us_per_cycle']:.0f}" for name in ("controller", "drive", "api")
           if f"{name}_cpu_us_per_cycle" in result]
    return (f"{kind:10s} lateness p99 {p99 if p99 is None else round(p99):>6} us, "
            f">500 us {100 * result.get('share_later_than_500_us', 0):.2f}%, "
            f"missed {result.get('missed_ticks', 0):.0f}, link errors {result.get('link_errors', 0):.0f}, "
            f"extrapolated {result.get('extrapolated_readings', 0):.0f}, state {result['state_at_end']}"
            + (f", status {result['status_rps']:.0f} req/s" if "status_rps" in result else "")
            + (f", workbench {result['workbench_calls']}" if "workbench_calls" in result else "")
            + (f", CPU us per cycle: {', '.join(cpu)}" if cpu else "")
            + (f", host steal {100 * result['steal_share']:.1f}%" if "steal_share" in result else "")
            + (f", machine stalls: {result['later_than_500_us_in_stalls']} of {result['later_than_500_us']} cycles "
               f">500 us and {result['missed_ticks_in_stalls']:.0f} missed ticks (witness gaps "
               f"{result['witness_gaps']}, longest {result['longest_witness_gap_ms']:.1f} ms)"
               if "later_than_500_us_in_stalls" in result else "")
            + (f", controller at nice {result['nice']}" if result.get("nice") is not None else "")
            + f", load {result['load_average_1min']:.1f}")


def summarise(runs: list[dict]) -> dict:
    """Per scenario over its repeats: every p99 in order of size, the median, how many met the targets."""
    out: dict[str, dict] = {}
    for kind in dict.fromkeys(r["scenario"] for r in runs):
        mine = [r for r in runs if r["scenario"] == kind]
        # A p99 above the histogram's last bucket is not known (None, JSON null, as in the run's
        # own row): it sorts after every known one, so the median is None once they are half.
        known = sorted(round(r["lateness_p99_us"]) for r in mine if r.get("lateness_p99_us") is not None)
        p99s = known + [None] * (len(mine) - len(known))
        out[kind] = {"runs": len(mine), "lateness_p99_us": p99s, "median_p99_us": p99s[len(p99s) // 2],
                     "met": sum(r["met_targets"] for r in mine)}
        if all("met_targets_apart_from_stalls" in r for r in mine):
            out[kind]["met_apart_from_stalls"] = sum(r["met_targets_apart_from_stalls"] for r in mine)
    return out


if __name__ == "__main__":
    sys.exit(main())
