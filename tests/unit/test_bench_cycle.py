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
