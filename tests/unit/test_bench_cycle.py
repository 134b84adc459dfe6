"""The arithmetic of bench/cycle.py: what it reports must be what the service measured."""

import json
import os
import sys

import pytest

from bench import cycle


def _scrape(buckets: dict, cycles: float, missed: float = 0.0) -> dict:
    return {"buckets": buckets, "counters": {"cycles": cycles, "missed_ticks": missed}}


def test_window_takes_only_the_cycles_between_the_two_scrapes():
    bounds = [100e-6, 500e-6, 1e-3, float("inf")]
    before = _scrape(dict(zip(bounds, [50.0, 90.0, 100.0, 100.0])), 100, missed=2)
    # 1,000 cycles in the window: 980 within 500 us, 10 more within 1 ms, 10 later.
    after = _scrape(dict(zip(bounds, [50.0 + 500, 90.0 + 980, 100.0 + 990, 100.0 + 1000])), 1100, missed=3)
    out = cycle.window(before, after)
    assert out["lateness_cycles"] == 1000
    assert out["cycles"] == 1000
    assert out["missed_ticks"] == 1
    assert out["share_later_than_500_us"] == pytest.approx(0.02)
    # The 99th percentile is the 990th cycle: at the end of the 500 us-1 ms bucket.
    assert out["lateness_p99_us"] == pytest.approx(1000.0)


def test_window_interpolates_within_a_bucket():
    bounds = [100e-6, 500e-6, 1e-3, float("inf")]
    before = _scrape(dict(zip(bounds, [0.0] * 4)), 0)
    after = _scrape(dict(zip(bounds, [0.0, 980.0, 1000.0, 1000.0])), 1000)
    # The 990th cycle is half-way through the 20 cycles between 500 us and 1 ms.
    assert cycle.window(before, after)["lateness_p99_us"] == pytest.approx(750.0)


def test_window_says_so_when_the_p99_is_above_the_last_bucket():
    bounds = [500e-6, 1e-3, float("inf")]
    before = _scrape(dict(zip(bounds, [0.0] * 3)), 0)
    after = _scrape(dict(zip(bounds, [900.0, 950.0, 1000.0])), 1000)
    assert cycle.window(before, after)["lateness_p99_us"] is None


def _run(scenario="c", p99=400.0, missed=0.0, link_errors=0.0, fault=False, rps=None):
    run = {"scenario": scenario, "lateness_p99_us": p99, "missed_ticks": missed, "link_errors": link_errors,
           "fault_seen": fault}
    if rps is not None:
        run["status_rps"] = rps
    return run


@pytest.mark.parametrize("run, met", [
    (_run(), True),
    (_run(p99=500.0), True),
    (_run(p99=501.0), False),
    (_run(p99=None), False),
    (_run(missed=1.0), False),
    (_run(link_errors=1.0), False),
    (_run(fault=True), False),
    (_run(scenario="a", rps=1500.0), True),
    (_run(scenario="a", rps=900.0), False),
])
def test_the_targets_are_the_issues(run, met):
    assert cycle.met_targets(run) is met


def test_the_summary_gives_every_run_and_counts_the_ones_that_met():
    runs = [_run(p99=p) | {"met_targets": p <= 500} for p in (620.0, 310.0, 480.0)]
    runs.append(_run(scenario="a", p99=None) | {"met_targets": False})
    summary = cycle.summarise(runs)
    assert summary["c"] == {"runs": 3, "lateness_p99_us": [310, 480, 620], "median_p99_us": 480, "met": 2}
    assert summary["a"]["lateness_p99_us"] == [None]
    assert summary["a"]["median_p99_us"] is None


def test_a_p99_above_the_last_bucket_sorts_last_and_the_summary_is_strict_json():
    runs = [_run(p99=p) | {"met_targets": False} for p in (None, 620.0, None)]
    summary = cycle.summarise(runs)
    assert summary["c"]["lateness_p99_us"] == [620, None, None]
    assert summary["c"]["median_p99_us"] is None
    text = json.dumps(summary, allow_nan=False)  # raises on Infinity or NaN
    assert json.loads(text) == summary


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_cpu_time_of_a_process_grows_with_the_work_it_does():
    start = cycle._process_cpu_s(os.getpid())
    tick = 1.0 / os.sysconf("SC_CLK_TCK")
    spent, x = start, 0
    while spent < start + 2 * tick:  # work until the kernel has counted two clock ticks of it
        x += sum(range(10_000))
        spent = cycle._process_cpu_s(os.getpid())
    assert spent >= start + 2 * tick
    assert cycle._process_cpu_s(2 ** 22 + 7) == 0.0  # no such process: nothing, not an error


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_descendants_finds_grandchildren(tmp_path):
    import subprocess

    script = "import subprocess, sys; p = subprocess.Popen([sys.executable, '-c', 'import sys; sys.stdin.read()'], " \
             "stdin=subprocess.PIPE); print(p.pid, flush=True); sys.stdin.read(); p.stdin.close(); p.wait()"
    child = subprocess.Popen([sys.executable, "-c", script], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    try:
        grandchild = int(child.stdout.readline())
        found = cycle._descendants(os.getpid())
        assert child.pid in found and grandchild in found
    finally:
        child.stdin.close()
        child.wait(30)
        child.stdout.close()


@pytest.mark.skipif(not os.path.exists("/proc/stat"), reason="reads /proc/stat")
def test_steal_is_a_part_of_the_machines_cpu_time_and_never_goes_back():
    first = cycle.machine_steal()
    assert first is not None
    x = 0
    for i in range(200000):  # some CPU time passes
        x += i
    second = cycle.machine_steal()
    assert 0 <= first[0] <= first[1] and 0 <= second[0] <= second[1]
    assert second[0] >= first[0] and second[1] >= first[1]


def test_the_plan_compares_the_controllers_weight_unless_told_not_to():
    plan = cycle.build_plan(["baseline", "a", "c", "d"], cycle.parse_args([]))
    rows = {name: (load, config) for name, load, config in plan}
    # The defaults run a, c and d without real time at nice -10; the comparison at nice 0.
    assert rows["a-controller-nice-0"] == ("a", {"cycle": {"nice": 0}})
    assert rows["c-controller-nice-0"] == ("c", {"cycle": {"nice": 0}})
    assert rows["d-ordinary-controller-nice-0"] == ("d", {"cycle": {"nice": 0}})
    assert rows["d-ordinary"] == ("d", None) and rows["a"] == ("a", None)
    quiet = cycle.build_plan(["a"], cycle.parse_args(["--no-compare-controller-nice"]))
    assert [name for name, _, _ in quiet] == ["a"]
    only_b = cycle.build_plan(["b"], cycle.parse_args([]))
    assert not any("controller-nice" in name for name, _, _ in only_b)  # b has no such row


def test_a_repeat_of_zero_is_refused(capsys):
    with pytest.raises(SystemExit):
        cycle.parse_args(["--repeat", "0"])
    assert "--repeat must be at least 1" in capsys.readouterr().err


# --- the stall witness ---------------------------------------------------------------------------
def _late(due: float, lateness_us: float, missed: int = 0) -> dict:
    return {"due_monotonic_s": due, "lateness_us": lateness_us, "missed_ticks": missed}


def _witness(cpu: int, gaps: list) -> dict:
    return {"cpu": cpu, "scheduling": "SCHED_FIFO 1", "gaps": gaps}


def test_a_late_cycle_is_a_stall_only_where_every_witness_stood_still_then():
    # The machine stood still from 10.000 to 10.014 s: the witness's gap, and a cycle due at 10.004
    # that started at 10.0145 (10.5 ms late).  A cycle late at 20 s (its CPU busy, the other
    # CPU's witness awake) is not a stall.
    reports = [_witness(0, [[9.9995, 10.0142]])]
    in_stall = _late(10.004, 10_500.0)
    ordinary = _late(20.0, 4_000.0)
    assert cycle.in_stall(in_stall, reports, 0.01)
    assert not cycle.in_stall(ordinary, reports, 0.01)
    # With a second witness that was awake then, the machine did not stand still.
    assert not cycle.in_stall(in_stall, reports + [_witness(1, [[30.0, 30.01]])], 0.01)
    # A cycle after missed ticks: the stall began at its first missed tick, not at its own.
    after_missed = _late(10.01, 4_300.0, missed=1)  # first missed tick 10.000, started 10.0143
    assert cycle.in_stall(after_missed, reports, 0.01)
    assert not cycle.in_stall(_late(10.03, 4_300.0, missed=1), reports, 0.01)
    # No witness: nothing is put down to a stall.
    assert not cycle.in_stall(in_stall, [], 0.01)


def test_stall_attribution_counts_and_leaves_the_stalls_out():
    reports = [_witness(0, [[9.9995, 10.0142], [50.0, 50.003]])]
    late = [_late(10.004, 10_500.0), _late(10.01, 4_300.0, missed=1)] + [_late(20.0 + i, 700.0) for i in range(5)]
    out = cycle.stall_attribution(late, reports, window_s=100.0, cycles=1000.0, period_s=0.01)
    assert out["later_than_500_us"] == 7 and out["later_than_500_us_in_stalls"] == 2
    assert out["missed_ticks_in_stalls"] == 1
    assert out["share_later_than_500_us_apart_from_stalls"] == pytest.approx(5 / 1000)
    assert out["witness_gaps"] == 2 and out["longest_witness_gap_ms"] == pytest.approx(14.7)
    assert out["witness_gap_share"] == pytest.approx((0.0147 + 0.003) / 100.0)
    # The targets apart from stalls: 0.5 % of the other cycles late, the missed tick in a stall.
    result = {"scenario": "d", "missed_ticks": 1, "lateness_p99_us": 900.0, "link_errors": 0, **out}
    assert not cycle.met_targets(result)
    assert cycle.met_targets(result, apart_from_stalls=True)
    # A missed tick outside the stalls, or a link error, still fails.
    assert not cycle.met_targets(result | {"missed_ticks": 2}, apart_from_stalls=True)
    assert not cycle.met_targets(result | {"link_errors": 1}, apart_from_stalls=True)
    # More than 1 % of the other cycles late fails too.
    assert not cycle.met_targets(result | {"share_later_than_500_us_apart_from_stalls": 0.02},
                                 apart_from_stalls=True)


def test_the_witnesses_keep_off_the_controllers_cpu():
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip("needs two CPUs")
    assert cycle.witness_cpus({"cpu": cpus[-1]}) == cpus[:-1]
    assert cycle.witness_cpus({"cpu": None, "realtime_priority": 20}) == cpus  # below the real-time controller
    assert cycle.witness_cpus({"cpu": None, "realtime_priority": None}) == []  # it would compete


def test_the_witness_reports_the_time_it_was_stopped():
    import signal
    import time

    cpu = sorted(os.sched_getaffinity(0))[0]
    witness = cycle.start_witnesses([cpu])[0]  # watching once this returns
    try:
        # Stopped for a hundred of its wake-ups, as a stopped machine would stop it.
        os.kill(witness.pid, signal.SIGSTOP)
        stopped = time.monotonic()
        time.sleep(0.1)
        resumed = time.monotonic()
        os.kill(witness.pid, signal.SIGCONT)
    finally:
        report = cycle.stop_witnesses([witness])[0]
    assert report["cpu"] == cpu and report["wakes"] > 0
    assert report["scheduling"].startswith(("SCHED_FIFO", "nice"))
    assert report["start_monotonic_s"] < stopped
    assert [g for g in report["gaps"] if g[0] <= stopped and g[1] >= resumed], report["gaps"]


def test_the_witness_refuses_a_gap_shorter_than_its_period(capsys):
    from bench import stall_witness

    with pytest.raises(SystemExit):
        stall_witness.main(["--cpu", "0", "--period-us", "1000", "--gap-us", "500"])
    assert "--gap-us" in capsys.readouterr().err
