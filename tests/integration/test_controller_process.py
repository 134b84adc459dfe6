"""The controller in its own process: what happens when either process dies, a stop while the
API is busy, and the link debounce's stated worst case, on the simulated drive.

Three processes as users run them (tests/service_harness.py): the simulated drive, the
controller, the API (``xymount serve``).  Waits are bounded polls of the API or of the drive.

Timing these tests need: the stop-while-busy test and the pulled-cable test compare times the
controller measures against one period and against the stated worst case, with an allowance of
50 ms for the machine; the harness asks for real-time scheduling for the controller
(``cycle.realtime_priority``), which makes that allowance ample where it is permitted.
"""

from __future__ import annotations

import math
import re
import threading
import time

import pytest

from service.control.targets import Sidereal
from simulator.config import SimulatorConfig
from service.pointing.observations import write_csv
from tests.helpers import simulated_run
from tests.service_harness import RunningService

pytestmark = pytest.mark.slow

CLIENT_LOSS_S = 0.5
MACHINE_ALLOWANCE_S = 0.05


def descendants(pid: int) -> set[int]:
    """Every process below ``pid`` (read from /proc: children, their children, ...)."""
    import os

    parents = {}
    for entry in os.listdir("/proc"):
        if entry.isdigit():
            try:
                with open(f"/proc/{entry}/stat") as f:
                    parents[int(entry)] = int(f.read().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
    found, frontier = set(), {pid}
    while frontier:
        frontier = {child for child, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped, counts as ended)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def poll(condition, what: str, max_polls: int = 4000, pause_s: float = 0.005):
    """``condition()`` until it is truthy (bounded); returns its value."""
    for _ in range(max_polls):
        value = condition()
        if value:
            return value
        time.sleep(pause_s)
    raise AssertionError(f"gave up waiting for {what}")


def a_star_up_now(svc) -> Sidereal:
    epoch = svc.controller.time_source.epoch_unix_s
    utc = epoch + svc.simulator.device.clock.now_s()
    for ra in range(0, 360, 3):
        star = Sidereal(float(ra), 30.0, svc.config.site, name=f"star {ra}")
        place = star.observed(utc)
        if 40.0 < place.el_deg < 70.0:
            return star
    raise AssertionError("no star up")


def axes_at_rest(svc) -> bool:
    """Both axes braked to rest and held (what a stop command or the watchdog leaves)."""
    _, mode_l, mode_b, moving_l, moving_b = svc.simulator.atomic(
        ("call", "update", ()), ("get", "axis_l.mode.value"), ("get", "axis_b.mode.value"),
        ("get", "axis_l.moving"), ("get", "axis_b.moving"))
    return mode_l == mode_b == "hold" and not (moving_l or moving_b)


def test_kill_9_of_the_api_while_tracking_stops_the_axes_after_the_stated_time_and_reattaches(tmp_path):
    with RunningService(tmp_path / "svc", speed=10.0, cycle={"client_loss_s": CLIENT_LOSS_S}) as svc:
        star = a_star_up_now(svc)
        r = svc.post("/track", {"ra_deg": star.ra_deg, "dec_deg": star.dec_deg, "name": star.name})
        assert r.status_code == 200, r.text
        svc.wait_for(lambda s: s["state"] == "TRACKING", "the star to be acquired")
        assert not axes_at_rest(svc)

        # The API's own children (its analysis worker, the forkserver it comes from): they
        # must not outlive it.  A fit first, so the worker is surely running.
        fit = svc.post("/fit", content=b"l_deg,b_deg,dl_arcsec,db_arcsec\n" + b"".join(
            f"{i * 7 % 150 - 75},{i * 11 % 140 - 70},{i % 5},{i % 3}\n".encode() for i in range(30)),
            params={"preset": "basic"}, headers={"content-type": "text/csv"})
        assert fit.status_code == 200, fit.text
        children = descendants(svc.api.proc.pid)
        assert children, "the API process has no analysis worker"
        killed_at = time.monotonic()
        svc.api.proc.kill()  # SIGKILL, as a crash; reaped below
        at_rest = axes_at_rest(svc)
        # Still tracking: the controller waits client_loss_s first.  The look must come before
        # that time to say so; on a busy machine it may not, and the controller's own account
        # of the wait (checked after the re-attach) still holds.
        if time.monotonic() - killed_at < CLIENT_LOSS_S * 0.8:
            assert not at_rest
        svc.kill_api()  # reaps the process; returns once its output is closed, so after its worker ended
        poll(lambda: not any(alive(pid) for pid in children), "the API's analysis worker to end with it")
        poll(lambda: axes_at_rest(svc), "the controller to stop the axes")
        stopped_after = time.monotonic() - killed_at
        print(f"\nkill -9 of the API: the axes were at rest {stopped_after:.2f} s later "
              f"(client_loss_s = {CLIENT_LOSS_S})")
        assert stopped_after >= CLIENT_LOSS_S * 0.8  # it waited for the configured time first
        assert stopped_after < CLIENT_LOSS_S + 5.0
        # The controller kept the drive's heartbeat going: its watchdog never fired.
        watchdog_s = svc.config.link.watchdog_timeout_s / 10.0  # device seconds at 10x
        deadline = time.monotonic() + 3 * watchdog_s
        poll(lambda: time.monotonic() > deadline, "three watchdog periods", pause_s=0.05)
        assert svc.simulator.device.watchdog_stopped is False

        svc.start_api()  # re-attaches to the controller that kept running
        s = svc.status()
        assert s["state"] == "IDLE" and "client lost" in s["reason"], s
        # The controller says how long it heard nothing before it stopped the axes: at least the
        # configured time (a few cycles more on a busy machine), never less.
        waited = float(re.search(r"for ([0-9.]+) s \(cycle.client_loss_s", s["reason"]).group(1))
        assert CLIENT_LOSS_S <= waited < CLIENT_LOSS_S + 2.0, s["reason"]
        assert s["controller"]["client_losses"] == 1 and s["controller"]["attached"]
        r = svc.post("/track", {"ra_deg": star.ra_deg, "dec_deg": star.dec_deg, "name": star.name})
        assert r.status_code == 200, r.text
        svc.wait_for(lambda s: s["state"] == "TRACKING", "tracking again after the re-attach")


def test_kill_9_of_the_controller_is_reported_as_fault_and_the_drive_stops_the_axes(tmp_path):
    with RunningService(tmp_path / "svc", speed=10.0) as svc:
        r = svc.post("/slew", {"l_deg": 60.0, "b_deg": -40.0})
        assert r.status_code == 200, r.text
        svc.wait_for(lambda s: s["state"] == "SLEWING" and s["target"] and "setpoint_l_deg" in s["target"], "the slew")
        svc.controller_process.kill()
        s = svc.wait_for(lambda s: s["state"] == "FAULT", "FAULT after the controller died")
        assert "controller" in s["fault"] and s["controller"]["attached"] is False, s
        r = svc.post("/slew", {"l_deg": 0.0, "b_deg": 0.0})
        assert r.status_code == 409 and "controller" in r.json()["message"], r.text
        poll(lambda: svc.simulator.device.watchdog_stopped, "the drive's watchdog to stop the axes")
        poll(lambda: axes_at_rest(svc), "the axes to come to rest")


def test_a_stop_reaches_the_cycle_within_one_period_while_the_api_is_busy_with_a_long_fit(tmp_path):
    with RunningService(tmp_path / "svc", speed=1.0) as svc:
        r = svc.post("/slew", {"l_deg": 60.0, "b_deg": -40.0})  # some 20 s: moving throughout
        assert r.status_code == 200, r.text
        svc.wait_for(lambda s: s["state"] == "SLEWING" and s["target"] and "setpoint_l_deg" in s["target"], "the slew")
        text = write_csv(simulated_run(SimulatorConfig().errors, n=20000, noise_arcsec=1.0, seed=5))
        fit_result = {}

        def long_fit():
            fit_result["response"] = svc.post("/fit", content=text.encode(), params={"preset": "xue2011"},
                                              headers={"content-type": "text/csv"})

        worker = threading.Thread(target=long_fit)
        worker.start()
        try:
            poll(lambda: worker.is_alive(), "the fit to be under way")
            sent = time.monotonic()
            r = svc.post("/stop")
            round_trip = time.monotonic() - sent
            busy = worker.is_alive()
        finally:
            worker.join(120.0)
        assert r.status_code == 200, r.text
        applied = r.json()["applied_after_s"]
        period = 1.0 / svc.config.cycle.rate_hz
        print(f"\nstop while a 20,000-point fit runs: applied {applied * 1e3:.2f} ms after the controller read it "
              f"(period {period * 1e3:.0f} ms); HTTP round trip {round_trip * 1e3:.0f} ms; fit still running: {busy}")
        assert busy, "the fit ended before the stop was answered: the test did not test a busy API"
        assert applied <= period + MACHINE_ALLOWANCE_S
        assert fit_result["response"].status_code == 200
        svc.wait_for(lambda s: s["state"] in ("STOPPING", "IDLE"), "the stop")


def test_a_pulled_cable_faults_within_the_stated_worst_case(tmp_path):
    with RunningService(tmp_path / "svc", speed=1.0) as svc:
        r = svc.post("/slew", {"l_deg": 40.0, "b_deg": 20.0})
        assert r.status_code == 200
        svc.wait_for(lambda s: s["state"] == "SLEWING" and s["target"] and "setpoint_l_deg" in s["target"], "the slew")
        cycle, link = svc.config.cycle, svc.config.link
        period = 1.0 / cycle.rate_hz
        worst = period + (cycle.fault_after_cycles - 1) * period * math.ceil(link.timeout_s / period + 0.01) \
            + link.timeout_s
        pulled = time.time()
        svc.simulator.device.faults.drop_link = True
        s = svc.wait_for(lambda s: s["state"] == "FAULT", "FAULT after the cable was pulled")
        to_stop = s["since_unix_s"] - pulled
        print(f"\npulled cable -> FAULT and stop command: {to_stop * 1e3:.1f} ms (stated worst case {worst * 1e3:.0f} ms)")
        assert worst < 0.100  # the target at 100 Hz with the default configuration
        assert to_stop <= worst + MACHINE_ALLOWANCE_S
        assert "no fresh encoder reading for 3 cycles" in s["fault"]
