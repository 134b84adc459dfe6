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
