"""cycle.realtime_priority: the event loop's thread goes under SCHED_FIFO, or the service warns."""

import logging
import os

import pytest

from service.control.scheduling import use_realtime_scheduling
from service.config import ServiceConfig


def test_config_accepts_a_priority_and_refuses_nonsense():
    base = {"site": {"latitude_deg": 43.8, "longitude_deg": 125.3}}
    assert ServiceConfig.model_validate(base).cycle.realtime_priority == 0
    assert ServiceConfig.model_validate({**base, "cycle": {"realtime_priority": 10}}).cycle.realtime_priority == 10
    with pytest.raises(Exception, match="less than or equal to 99"):
        ServiceConfig.model_validate({**base, "cycle": {"realtime_priority": 150}})


def run_in_child(code: str) -> str:
    """Run ``code`` in a fresh interpreter (so the test process keeps ordinary scheduling)."""
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    return out.stdout.strip()


def test_every_thread_gets_sched_fifo_when_permitted_and_children_do_not():
    code = """
import os, threading, subprocess, sys
from service.control.scheduling import use_realtime_scheduling
started = threading.Event(); done = threading.Event()
worker = threading.Thread(target=lambda: (started.set(), done.wait(10))); worker.start(); started.wait(10)
ok = use_realtime_scheduling(5)
policies = {os.sched_getscheduler(int(t)) & 0xff for t in os.listdir('/proc/self/task')}
child = subprocess.run([sys.executable, '-c', 'import os; print(os.sched_getscheduler(0))'],
                       capture_output=True, text=True).stdout.strip()
done.set(); worker.join()
print(ok, sorted(policies), child)
"""
    ok, *rest = run_in_child(code).split(" ", 1)
    policies, child = rest[0].rsplit(" ", 1)
    if ok == "True":
        assert policies == f"[{os.SCHED_FIFO}]"  # both threads, not only the caller
    else:  # not root and no CAP_SYS_NICE: a warning, ordinary scheduling everywhere
        assert policies == f"[{os.SCHED_OTHER}]"
    assert child == str(os.SCHED_OTHER)


def test_a_refusal_is_a_warning_not_a_crash(monkeypatch, caplog):
    def refuse(*_args):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with caplog.at_level(logging.WARNING, logger="service.control.scheduling"):
        assert use_realtime_scheduling(10) is False
    assert "cannot use real-time scheduling" in caplog.text


def test_the_short_slice_reaches_every_thread_without_privilege():
    code = """
import os, threading
from service.control.scheduling import request_short_slice
started = threading.Event(); done = threading.Event()
worker = threading.Thread(target=lambda: (started.set(), done.wait(10))); worker.start(); started.wait(10)
try:
    os.setuid(65534)  # nobody: the slice must not need a privilege (skipped when not root)
except PermissionError:
    pass
ok = request_short_slice(250)
slices = set()
for t in os.listdir('/proc/self/task'):
    for line in open(f'/proc/self/task/{t}/sched'):
        if line.startswith('se.slice'):
            slices.add(int(line.split(':')[1]))
policies = {os.sched_getscheduler(int(t)) for t in os.listdir('/proc/self/task')}
done.set(); worker.join()
print(ok, sorted(slices), sorted(policies))
"""
    ok, slices, policies = run_in_child(code).split(" ", 2)
    if slices == "[]":
        pytest.skip("this kernel does not show its scheduler slice (/proc/<pid>/sched has no se.slice)")
    assert ok == "True"
    assert slices == "[250000]"  # nanoseconds, on both threads
    assert policies == f"[{os.SCHED_OTHER}]"  # still the ordinary policy


def test_slice_config_bounds():
    base = {"site": {"latitude_deg": 43.8, "longitude_deg": 125.3}}
    assert ServiceConfig.model_validate(base).cycle.slice_us == 100.0
    assert ServiceConfig.model_validate({**base, "cycle": {"slice_us": None}}).cycle.slice_us is None
    with pytest.raises(Exception, match="greater than or equal to 100"):
        ServiceConfig.model_validate({**base, "cycle": {"slice_us": 10}})


def test_a_refused_slice_is_a_warning_not_a_crash(monkeypatch, caplog):
    import platform

    monkeypatch.setattr(platform, "machine", lambda: "vax")
    from service.control.scheduling import request_short_slice

    with caplog.at_level(logging.WARNING, logger="service.control.scheduling"):
        assert request_short_slice(100) is False
    assert "system call number is not known" in caplog.text


def test_the_cpu_wakeup_latency_is_held_while_the_process_lives():
    if not os.access("/dev/cpu_dma_latency", os.W_OK):
        pytest.skip("/dev/cpu_dma_latency is not writable here (needs root)")

    def current() -> int:
        with open("/dev/cpu_dma_latency", "rb") as f:
            return int.from_bytes(f.read(4), "little", signed=True)

    before = current()
    code = """
import sys
from service.control.scheduling import hold_cpu_wakeup_latency
ok = hold_cpu_wakeup_latency(7)
print(ok, int.from_bytes(open('/dev/cpu_dma_latency', 'rb').read(4), 'little', signed=True))
"""
    ok, during = run_in_child(code).split()
    assert ok == "True" and int(during) == min(7, before)
    assert current() == before  # the request ended with the process


def test_a_refused_wakeup_latency_is_a_warning(monkeypatch, caplog):
    from service.control import scheduling

    def refuse(*_args):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(scheduling.os, "open", refuse)
    with caplog.at_level(logging.WARNING, logger="service.control.scheduling"):
        assert scheduling.hold_cpu_wakeup_latency(0) is False
    assert "cannot hold the CPU wake-up latency" in caplog.text


def test_the_linear_algebra_library_is_held_to_the_threads_asked_for():
    code = """
import numpy
from threadpoolctl import threadpool_info
from service.control.scheduling import limit_blas_threads, tune_process
from service.config import CycleConfig
blas = lambda: sorted({p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"})
found = blas()
set_to = limit_blas_threads(1)
after_one = blas()
tune_process(CycleConfig(slice_us=None))
after_tune = blas()
print(found, set_to, after_one, after_tune)
"""
    found, set_to, after_one, after_tune = run_in_child(code).split(" ")
    if found == "[]":
        pytest.skip("numpy here links no BLAS that threadpoolctl can reach")
    assert (set_to, after_one, after_tune) == ("1", "[1]", "[1]")


def test_the_analysis_threads_config_bounds():
    base = {"site": {"latitude_deg": 43.8, "longitude_deg": 125.3}}
    assert ServiceConfig.model_validate(base).api.analysis_blas_threads == 1
    assert ServiceConfig.model_validate({**base, "api": {"analysis_blas_threads": 2}}).api.analysis_blas_threads == 2
    for bad in (0, -1, 1000, "many"):
        with pytest.raises(ValueError, match="analysis_blas_threads"):
            ServiceConfig.model_validate({**base, "api": {"analysis_blas_threads": bad}})


def test_lower_priority_reaches_every_thread_and_never_lowers_a_nice_value():
    code = """
import os, threading
from service.control.scheduling import lower_priority
def nices():
    found = set()
    for t in os.listdir('/proc/self/task'):
        try:
            found.add(os.getpriority(os.PRIO_PROCESS, int(t)))
        except ProcessLookupError:  # a thread that has just ended
            pass
    return sorted(found)
started = threading.Event(); done = threading.Event()
worker = threading.Thread(target=lambda: (started.set(), done.wait(10))); worker.start(); started.wait(10)
base = os.getpriority(os.PRIO_PROCESS, 0)  # the test may itself run niced
before = [n - base for n in nices()]
now = lower_priority(base + 5) - base
after = [n - base for n in nices()]
later = []
t = threading.Thread(target=lambda: later.append(os.getpriority(os.PRIO_PROCESS, 0) - base)); t.start(); t.join()
again = lower_priority(base + 3) - base  # asks for less: keeps 5 more
done.set(); worker.join()
print(before, now, after, later, again, [n - base for n in nices()])
"""
    if os.getpriority(os.PRIO_PROCESS, 0) > 14:
        pytest.skip("the tests run at a nice value too high to raise by 5")
    out = run_in_child(code)
    assert out == "[0] 5 [5] [5] 5 [5]", out


@pytest.mark.parametrize("setting, usable, expected", [
    ("auto", {0, 1}, 1), ("auto", {0, 1, 2, 3}, 3), ("auto", {2, 5}, 5),
    ("auto", {0}, None),  # one CPU: nothing to keep apart
    ("auto", set(), None), (0, {0, 1}, 0), (None, {0, 1}, None),
])
def test_the_controller_cpu_auto_is_the_highest_usable_one(setting, usable, expected):
    from service.control.scheduling import controller_cpu

    assert controller_cpu(setting, usable) == expected


@pytest.mark.parametrize("setting, cycle, usable, expected", [
    ("auto", "auto", {0, 1}, {0}), ("auto", "auto", {0, 1, 2, 3}, {0, 1, 2}),
    ("auto", 0, {0, 1, 2}, {1, 2}),  # the controller pinned by hand: the workers keep off that one
    ("auto", "auto", {0}, None),  # one CPU: the workers share it
    ("auto", None, {0, 1}, None),  # the controller on any CPU: no CPU to keep off
    ("auto", 7, {0, 1}, None),  # a controller CPU this process cannot use: nothing to take away
    ([1], "auto", {0, 1}, {1}),  # named by hand: as named, even the controller's
    (None, "auto", {0, 1}, None),
])
def test_the_analysis_cpus_auto_are_all_but_the_controllers(setting, cycle, usable, expected):
    from service.control.scheduling import analysis_cpus

    assert analysis_cpus(setting, cycle, usable) == expected


@pytest.mark.parametrize("section, key, value, ok", [
    ("cycle", "cpu", "auto", True), ("cycle", "cpu", 3, True), ("cycle", "cpu", None, True),
    ("cycle", "cpu", -1, False), ("cycle", "cpu", 1024, False), ("cycle", "cpu", "any", False),
    ("api", "analysis_cpus", [0, 2], True), ("api", "analysis_cpus", "auto", True),
    ("api", "analysis_cpus", None, True), ("api", "analysis_cpus", [], False),
    ("api", "analysis_cpus", [-1], False), ("api", "analysis_cpus", "all", False),
])
def test_the_cpu_settings_are_checked(section, key, value, ok):
    data = {"site": {"latitude_deg": 40.0, "longitude_deg": 10.0}, section: {key: value}}
    if ok:
        assert getattr(getattr(ServiceConfig.model_validate(data), section), key) == value
    else:
        with pytest.raises(ValueError):
            ServiceConfig.model_validate(data)


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs a Linux machine with two or more CPUs")
def test_the_controller_takes_its_cpu_by_default():
    code = """
import os
from service.control.scheduling import tune_process
from service.config import CycleConfig
achieved = tune_process(CycleConfig(lock_memory=False, slice_us=None))
print(achieved["cpu"], sorted(os.sched_getaffinity(0)))
"""
    cpu, mask = run_in_child(code).split(" ", 1)
    assert int(cpu) == max(os.sched_getaffinity(0))
    assert mask == f"[{cpu}]"


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs a Linux machine with two or more CPUs")
def test_under_real_time_the_automatic_cpu_leaves_the_controller_free():
    code = """
import os
from service.control.scheduling import tune_process
from service.config import CycleConfig
mask = sorted(os.sched_getaffinity(0))
auto = tune_process(CycleConfig(lock_memory=False, slice_us=None, realtime_priority=5))
named = tune_process(CycleConfig(lock_memory=False, slice_us=None, realtime_priority=5, cpu=mask[0]))
print(auto["realtime_priority"], auto["cpu"], named["cpu"], sorted(os.sched_getaffinity(0)) == [mask[0]])
"""
    priority, auto_cpu, named_cpu, pinned = run_in_child(code).split()
    first = min(os.sched_getaffinity(0))
    if priority == "5":  # SCHED_FIFO granted: auto does not pin, a number still does
        assert auto_cpu == "None"
    else:  # refused: ordinary scheduling, so auto pins as always
        assert auto_cpu == str(max(os.sched_getaffinity(0)))
    assert named_cpu == str(first) and pinned == "True"


def test_the_controller_nice_config_bounds():
    base = {"site": {"latitude_deg": 43.8, "longitude_deg": 125.3}}
    assert ServiceConfig.model_validate(base).cycle.nice == -10
    assert ServiceConfig.model_validate({**base, "cycle": {"nice": None}}).cycle.nice is None
    assert ServiceConfig.model_validate({**base, "cycle": {"nice": 0}}).cycle.nice == 0
    for bad, words in ((-21, "greater than or equal to -20"), (20, "less than or equal to 19"),
                       ("high", "valid integer")):
        with pytest.raises(ValueError, match=words):
            ServiceConfig.model_validate({**base, "cycle": {"nice": bad}})


_NICE_CHILD = """
import logging, os, sys, threading
logging.basicConfig(stream=sys.stdout, level=logging.WARNING, format="%(message)s")
from service.control.scheduling import raise_priority
started = threading.Event(); done = threading.Event()
worker = threading.Thread(target=lambda: (started.set(), done.wait(10))); worker.start(); started.wait(10)
if __DROP__ and os.geteuid() == 0:
    import resource
    try:
        resource.setrlimit(resource.RLIMIT_NICE, (__LIMIT__, __LIMIT__))  # what 'ulimit -e' or a container's ulimit sets
    except ValueError:  # this root may not raise the hard limit (no CAP_SYS_RESOURCE)
        print("cannot-set-limit")
        sys.exit(0)
    os.setuid(65534)  # nobody: no CAP_SYS_NICE
base = os.getpriority(os.PRIO_PROCESS, 0)
ok = raise_priority(-10)
nices = sorted({os.getpriority(os.PRIO_PROCESS, int(t)) for t in os.listdir('/proc/self/task')})
later = []
t = threading.Thread(target=lambda: later.append(os.getpriority(os.PRIO_PROCESS, 0))); t.start(); t.join()
done.set(); worker.join()
print(ok, base, nices, later)
"""


def test_the_controllers_nice_value_reaches_every_thread_or_is_refused_with_a_warning():
    out = run_in_child(_NICE_CHILD.replace("__DROP__", "False").replace("__LIMIT__", "0")).splitlines()
    ok, base, nices = out[-1].split(" ", 2)
    if ok == "True":  # root or CAP_SYS_NICE: both threads, and a thread started later inherits it
        assert nices == "[-10] [-10]"
    else:
        assert nices == f"[{base}] [{base}]"
        assert "cannot run the controller at nice -10" in out[0]


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping the privilege needs root to start with")
def test_without_the_privilege_the_nice_value_is_kept_and_the_controller_says_why():
    out = run_in_child(_NICE_CHILD.replace("__DROP__", "True").replace("__LIMIT__", "0")).splitlines()
    ok, base, nices = out[-1].split(" ", 2)
    assert ok == "False"
    assert nices == f"[{base}] [{base}]"  # unchanged on every thread
    assert "cannot run the controller at nice -10" in out[0] and "CAP_SYS_NICE" in out[0]


@pytest.mark.skipif(os.geteuid() != 0, reason="dropping the privilege needs root to start with")
def test_a_nice_limit_of_30_lets_an_ordinary_user_run_the_controller_at_minus_10():
    out = run_in_child(_NICE_CHILD.replace("__DROP__", "True").replace("__LIMIT__", "30")).splitlines()
    if out == ["cannot-set-limit"]:
        pytest.skip("root here may not raise the nice limit (no CAP_SYS_RESOURCE)")
    assert out[-1].split(" ", 2)[::2] == ["True", "[-10] [-10]"], out


def test_tune_process_keeps_the_short_slice_and_sets_the_nice_value_only_without_real_time():
    code = """
import os
from service.control.scheduling import tune_process
from service.config import CycleConfig
base = os.getpriority(os.PRIO_PROCESS, 0)
ordinary = tune_process(CycleConfig(lock_memory=False, cpu=None))
slices = set()
for t in os.listdir('/proc/self/task'):
    for line in open(f'/proc/self/task/{t}/sched'):
        if line.startswith('se.slice'):
            slices.add(int(line.split(':')[1]))
print(base, ordinary["nice"], os.getpriority(os.PRIO_PROCESS, 0), ordinary["slice_us"], sorted(slices))
"""
    base, reported, actual, slice_us, slices = run_in_child(code).split(" ", 4)
    assert reported == actual  # what the status reports is what the kernel has
    assert reported in ("-10", base)  # granted, or refused and unchanged
    if slices != "[]":  # the kernel shows its slice: the nice value did not undo it
        assert slice_us == "100.0" and slices == "[100000]"
    code = """
import os
from service.control.scheduling import tune_process
from service.config import CycleConfig
base = os.getpriority(os.PRIO_PROCESS, 0)
rt = tune_process(CycleConfig(lock_memory=False, slice_us=None, realtime_priority=5, cpu=None))
print(rt["realtime_priority"], rt["nice"], base, os.getpriority(os.PRIO_PROCESS, 0))
"""
    priority, reported, base, actual = run_in_child(code).split()
    assert reported == actual
    if priority == "5":  # under SCHED_FIFO a nice value does nothing, so none is asked for
        assert actual == base
