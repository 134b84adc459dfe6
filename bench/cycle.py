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


def measure(serve: Serve, kind: str, duration_s: float, files: dict, busy: bool = False) -> dict:
    import httpx

    with httpx.Client(base_url=serve.url, timeout=30) as root:
        helpers = start_helpers(kind, serve, duration_s, files)
        busy_loops = [subprocess.Popen([sys.executable, "-c", BUSY]) for _ in range(2)] if busy else []
        try:
            time.sleep(1.0 if busy else 0.0)  # the busy loops at full speed first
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
            cpu_after, steal_after = cpu_times(serve), machine_steal()
            status = root.get("/api/v1/status").json()
            results = [json.loads(p.communicate(timeout=600)[0].strip().splitlines()[-1]) for p in helpers]
        finally:
            for p in busy_loops:
                p.kill()
                p.wait()
    out = window(before, after)
    if out.get("cycles"):
        # CPU time per cycle, the processes' own accounting (it includes the kernel's work on
        # their behalf: a socket write that wakes the other end is most of a cycle's cost here).
        for name, spent in cpu_after.items():
            out[f"{name}_cpu_us_per_cycle"] = 1e6 * (spent - cpu_before[name]) / out["cycles"]
    if steal_before and steal_after and steal_after[1] > steal_before[1]:
        out["steal_share"] = (steal_after[0] - steal_before[0]) / (steal_after[1] - steal_before[1])
    process = (status.get("controller") or {}).get("process", {})  # what the controller's tuning achieved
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
                                     busy=load == "d")
                    result["scenario"] = kind
                    result["repeat"] = repeat
                    result["configuration"] = overrides or {}
                    result["met_targets"] = met_targets(result)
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
                  f"(median {line['median_p99_us']}), targets met in {line['met']} of {line['runs']}")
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


def met_targets(result: dict) -> bool:
    """The issue's targets at 100 Hz: 0 missed ticks, 0 link errors, no FAULT, lateness p99 <= 500 us
    (and for a, at least 1,000 status requests/s)."""
    p99 = result.get("lateness_p99_us")
    ok = (p99 is not None and p99 <= 500.0 and not result.get("missed_ticks") and not result.get("link_errors")
          and not result.get("fault_seen"))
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
    return out


if __name__ == "__main__":
    sys.exit(main())
