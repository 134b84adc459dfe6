"""The command cycle against an in-memory mount: states, faults, limits, model swaps, clamps."""

from __future__ import annotations

import asyncio
import math

import pytest

from service.config import ServiceConfig
from service.control.cycle import Controller, DeviceClockTime
from service.control.states import State
from service.errors import LimitError, StateError
from service.pointing.geometry import MountGeometry
from service.pointing.model import PointingModel
from tests.fake_mount import FakeMount

SITE = {"latitude_deg": 43.82, "longitude_deg": 125.28, "height_m": 250.0, "dut1_s": 0.0}


def make_config(**cycle) -> ServiceConfig:
    return ServiceConfig.model_validate({
        "site": SITE,
        "axes": {"L": {"min_deg": -95, "max_deg": 95, "max_rate_deg_s": 20.0, "max_accel_deg_s2": 40.0},
                 "B": {"min_deg": -85, "max_deg": 85, "max_rate_deg_s": 20.0, "max_accel_deg_s2": 40.0}},
        "cycle": {"rate_hz": 200.0, **cycle},
        # The wall clock's real sky: a declared filter keeps the Sun rule (tested in
        # test_mount_kinds.py) from refusing these slews at the hours the Sun is near them.
        "limits": {"solar_filter": True},
    })


async def until(controller: Controller, condition, max_cycles: int = 2000) -> int:
    """Wait, cycle by cycle (bounded), until ``condition()`` holds; returns the cycles waited."""
    start = controller.metrics.cycles
    while not condition():
        if controller.metrics.cycles - start > max_cycles:
            raise AssertionError(f"condition not reached in {max_cycles} cycles: {controller.status()}")
        await asyncio.sleep(controller.period_s / 2)
    return controller.metrics.cycles - start


def run(coro):
    return asyncio.run(coro)


def test_slew_settles_with_rate_and_acceleration_limits():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(3.0, -2.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            assert mount.commands[-1] == pytest.approx((3.0, -2.0), abs=1e-12)
            # Many small steps, not one jump (the profile itself is tested in test_limits).
            assert len(mount.commands) > 20
            steps = [max(abs(b[0] - a[0]), abs(b[1] - a[1])) for a, b in zip(mount.commands, mount.commands[1:])]
            assert max(steps) < 0.5
            # The slew is a straight line in (L, B): every setpoint lies on the segment.
            for l_deg, b_deg in mount.commands:
                assert b_deg == pytest.approx(-2.0 / 3.0 * l_deg, abs=1e-6)
            status = ctl.status()
            assert status["state"] == "TRACKING" and status["on_target"] is True
        finally:
            await ctl.close()
    run(main())


def test_model_is_applied_in_reverse_and_swapped_at_a_cycle_boundary():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        geometry = MountGeometry("xy")
        model = PointingModel(geometry, ("IL", "IB"), (36.0, -72.0))
        await ctl.start()
        try:
            await ctl.slew_lb(1.0, 1.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            assert mount.commands[-1] == pytest.approx((1.0, 1.0), abs=1e-12)
            n_before = len(mount.commands)
            result = await ctl.set_model(model, 7, "test")
            assert result["cycle"] >= 0 and ctl.metrics.model_swaps == 1
            await until(ctl, lambda: ctl.on_target and len(mount.commands) > n_before + 5)
            # true = encoder + model: the command is the target minus the model offsets.
            assert mount.commands[-1] == pytest.approx((1.0 - 36.0 / 3600.0, 1.0 + 72.0 / 3600.0), abs=1e-9)
            assert ctl.status()["model"] == {"id": 7, "name": "test"}
        finally:
            await ctl.close()
    run(main())


def test_stale_encoder_data_faults_within_three_cycles_and_stops():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(2.0, 0.0)
            await until(ctl, lambda: len(mount.commands) > 3)
            mount.frozen_time = mount._time()
            await until(ctl, lambda: ctl.sm.state is State.FAULT, max_cycles=50)
            fault_cycle = ctl.sm.history[-1].cycle
            assert 1 <= fault_cycle - ctl.link.last_good_cycle <= 3
            assert "stale encoder data" in ctl.status()["fault"]
            assert mount.stops == 1
            with pytest.raises(StateError, match="FAULT"):
                await ctl.slew_lb(0.0, 0.0)
            # Still FAULT many cycles later, even though the data is fresh again: only reset leaves it.
            mount.frozen_time = None
            await until(ctl, lambda: ctl.link.consecutive_bad == 0)
            start = ctl.metrics.cycles
            await until(ctl, lambda: ctl.metrics.cycles > start + 10)
            assert ctl.sm.state is State.FAULT
            await ctl.reset()
            assert ctl.sm.state is State.IDLE and ctl.status()["fault"] is None
        finally:
            await ctl.close()
    run(main())


def test_link_down_faults_within_three_cycles():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(2.0, 1.0)
            await until(ctl, lambda: len(mount.commands) > 3)
            mount.link_down = True
            await until(ctl, lambda: ctl.sm.state is State.FAULT, max_cycles=50)
            assert 1 <= ctl.sm.history[-1].cycle - ctl.link.last_good_cycle <= 3
            status = ctl.status()
            assert status["link"]["ok"] is False and status["link"]["errors"] >= 1
            assert "link error" in status["fault"]
            with pytest.raises(Exception, match="link"):
                await ctl.reset()
            assert ctl.sm.state is State.FAULT
            mount.link_down = False
            await ctl.reset()
            assert ctl.sm.state is State.IDLE
        finally:
            await ctl.close()
    run(main())


def test_drive_fault_faults_at_once_and_reset_is_refused_while_the_cause_is_present():
    async def main():
        from drivers.base import FaultCode

        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(1.0, 1.0)
            await until(ctl, lambda: len(mount.commands) > 2)
            mount.fault, mount.fault_cause = FaultCode.DRIVE_FAULT, True
            waited = await until(ctl, lambda: ctl.sm.state is State.FAULT, max_cycles=10)
            assert waited <= 2
            assert "DRIVE_FAULT" in ctl.status()["fault"] and mount.stops >= 1
            with pytest.raises(StateError, match="refused the reset"):
                await ctl.reset()
            mount.fault_cause = False
            await ctl.reset()
            assert ctl.sm.state is State.IDLE and mount.resets == 1
        finally:
            await ctl.close()
    run(main())


def test_limits_refuse_keyhole_horizon_and_travel_with_clear_messages():
    async def main():
        ctl = Controller(FakeMount(), make_config())
        await ctl.start()
        try:
            with pytest.raises(LimitError, match="keyhole"):
                await ctl.slew_lb(0.0, 87.0)
            with pytest.raises(LimitError, match="keyhole.*south"):
                await ctl.slew_azel(180.0, 4.0)
            with pytest.raises(LimitError, match="below the horizon limit"):
                await ctl.slew_azel(90.0, 3.0)
            with pytest.raises(LimitError, match="L axis travel"):
                # Allowed on the sky (el 10 deg) but needs L beyond +95: refused by the axis range.
                ctl.limits = type(ctl.limits)(make_config().axes.model_copy(update={
                    "L": make_config().axes.L.model_copy(update={"max_deg": 60.0})}), make_config().limits)
                await ctl.slew_azel(270.0, 20.0)
            assert ctl.sm.state is State.IDLE
        finally:
            await ctl.close()
    run(main())


def test_tracking_stops_when_the_star_reaches_the_horizon_limit():
    class FastSky(DeviceClockTime):
        def utc_unix_s(self, reading):
            return self.epoch_unix_s + 2000.0 * (reading.device_time_s if reading else 0.0)

    async def main():
        from service.control.targets import Sidereal

        config = make_config()
        # A star on the equator, setting in the west at about 8 deg elevation at the epoch.
        epoch = 1797206400.0
        probe = Sidereal(0.0, 0.0, config.site)
        ra = None
        for ra_try in range(0, 360, 1):
            probe = Sidereal(float(ra_try), 0.0, config.site)
            place = probe.observed(epoch)
            if 7.5 < place.el_deg < 9.0 and 180.0 < place.az_deg < 360.0:
                ra = float(ra_try)
                break
        assert ra is not None
        mount = FakeMount()
        ctl = Controller(mount, config, time_source=FastSky(epoch))
        await ctl.start()
        try:
            await ctl.track(ra, 0.0, name="setting star")
            await until(ctl, lambda: ctl.sm.state is State.IDLE, max_cycles=3000)
            reasons = [t.reason for t in ctl.sm.history]
            assert any("below the horizon limit" in r for r in reasons), reasons
        finally:
            await ctl.close()
    run(main())


def test_offset_moves_the_command_and_is_cleared_by_a_new_target():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(1.0, 2.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            await ctl.set_offset(36.0, -18.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            assert mount.commands[-1] == pytest.approx((1.01, 1.995), abs=1e-9)
            await ctl.slew_lb(1.0, 2.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            assert mount.commands[-1] == pytest.approx((1.0, 2.0), abs=1e-12)
            await ctl.stop()
            await until(ctl, lambda: ctl.sm.state is State.IDLE)
            assert mount.stops == 1
            await ctl.stop()  # a stop while IDLE still reaches the device
            assert mount.stops == 2 and ctl.sm.state is State.IDLE
            with pytest.raises(StateError, match="offset needs a target"):
                await ctl.set_offset(1.0, 1.0)
        finally:
            await ctl.close()
    run(main())


def test_cycle_keeps_time_and_reports_metrics():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await until(ctl, lambda: ctl.metrics.cycles >= 100)
            cycle = ctl.status()["cycle"]
            assert cycle["rate_hz"] == 200.0
            assert cycle["lateness_p50_us"] is not None and 0.0 <= cycle["lateness_p50_us"] < 5000.0
            assert set(cycle["stages"]) == {"read", "target", "model", "limits", "write", "total"}
            assert mount.heartbeats >= 1
            assert math.isfinite(cycle["lateness_max_us"])
        finally:
            await ctl.close()
    run(main())


def test_ticker_keeps_absolute_deadlines_and_reports_missed_ticks():
    import time

    from service.control.ticker import TimerfdTicker

    async def main():
        ticker = TimerfdTicker(200.0)
        try:
            first = await ticker.next()
            ticks = [await ticker.next() for _ in range(5)]
            # Deadlines are start + k * period exactly (never cumulative).
            for tick in [first] + ticks:
                assert tick.deadline_s == pytest.approx(ticker.start_s + tick.index * 0.005, abs=1e-12)
                assert tick.lateness_s >= 0.0
            assert [t.index for t in ticks] == list(range(first.index + 1, first.index + 6)) or \
                sum(t.missed for t in ticks) > 0
            # Block the loop for 10 periods on purpose: the next tick says how many were missed.
            time.sleep(0.05)
            late = await ticker.next()
            assert late.missed >= 8 and ticker.total_missed >= 8
            assert late.index - ticks[-1].index == late.missed + 1
            # And the schedule is not shifted: the next deadline is still on the original grid.
            after = await ticker.next()
            assert (after.deadline_s - ticker.start_s) / 0.005 == pytest.approx(after.index, abs=1e-6)
        finally:
            ticker.close()
    run(main())


def _timer_remaining_s(ticker) -> float:
    """Time until the ticker's timer next fires (timerfd_gettime), read from the kernel."""
    import ctypes

    from service.control import ticker as module

    lib = module._lib()
    lib.timerfd_gettime.argtypes = [ctypes.c_int, ctypes.POINTER(module._Itimerspec)]
    spec = module._Itimerspec()
    assert lib.timerfd_gettime(ticker._fd, ctypes.byref(spec)) == 0
    return spec.it_value.tv_sec + spec.it_value.tv_nsec * 1e-9


def test_an_early_ticker_fires_before_each_deadline_and_never_returns_before_it():
    import time

    from service.control.ticker import TimerfdTicker

    async def main():
        period, spin = 0.01, 0.0025
        ticker = TimerfdTicker(1 / period, spin_s=spin)
        try:
            def next_early_fire(now: float) -> float:
                k = math.floor((now + spin - ticker.start_s) / period) + 1
                return ticker.start_s + k * period - spin

            ticker.start()
            for i in range(6):
                if i:
                    tick = await ticker.next()
                    assert tick.woke_s >= tick.deadline_s  # polled up to its deadline, never before
                    assert tick.deadline_s == pytest.approx(ticker.start_s + tick.index * period, abs=1e-12)
                # The timer fires spin_s before each deadline (with spin_s 0 it would fire at the
                # deadline, 2.5 ms later than this allows).
                now = time.monotonic()
                assert _timer_remaining_s(ticker) <= next_early_fire(now) - now + 1e-6
        finally:
            ticker.close()
    run(main())


@pytest.mark.parametrize("spin_s", [-1e-6, 0.0026, float("nan"), float("inf")])
def test_an_early_wake_up_beyond_a_quarter_of_the_period_is_refused(spin_s):
    from service.control.ticker import TimerfdTicker

    with pytest.raises(ValueError, match="early wake-up"):
        TimerfdTicker(100.0, spin_s=spin_s)


def test_the_early_wake_up_is_off_by_default_and_keeps_to_a_quarter_period():
    assert Controller(FakeMount(), make_config(rate_hz=100.0)).early_wake_s == 0.0
    assert Controller(FakeMount(), make_config(rate_hz=100.0, spin_us=150.0)).early_wake_s == pytest.approx(150e-6)
    assert Controller(FakeMount(), make_config(rate_hz=1000.0, spin_us=2000.0)).early_wake_s == pytest.approx(250e-6)
    for bad in (-1.0, 2501.0, None):
        with pytest.raises(ValueError, match="spin_us"):
            make_config(spin_us=bad)


def test_an_unset_dut1_comes_from_the_iers_table():
    from service.control.earth import iers_table
    from service.control.targets import Sidereal

    config = ServiceConfig.model_validate({"site": {"latitude_deg": 10.0, "longitude_deg": 20.0}})
    star = Sidereal(10.0, 20.0, config.site)
    t = 1797206400.0
    star.observed(t)
    assert star.dut1_s == pytest.approx(iers_table().at(t).dut1_s) and star.dut1_s != 0.0
    configured = Sidereal(10.0, 20.0, make_config().site)
    configured.observed(t)
    assert configured.dut1_s == make_config().site.dut1_s


def test_the_debounce_rides_through_one_or_two_lost_replies_and_faults_on_the_third():
    """A lost reply is replaced by an extrapolated reading (counted); N = fault_after_cycles in a
    row is FAULT, at exactly the N-th bad cycle."""
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(30.0, 10.0)  # a long slew: the axes move throughout
            await until(ctl, lambda: len(mount.commands) > 10)
            for lost in (1, 2):
                before_cycles, before_extrapolated = ctl.metrics.cycles, ctl.metrics.extrapolated_readings
                mount.drop_reads = lost
                await until(ctl, lambda: mount.drop_reads == 0 and ctl.metrics.cycles > before_cycles + lost + 2)
                assert ctl.sm.state is State.SLEWING, ctl.sm.reason
                assert ctl.metrics.extrapolated_readings == before_extrapolated + lost
                assert ctl.link.consecutive_bad == 0 and ctl.link.ok
            # The trajectory went on through the lost cycles: the setpoints kept advancing.
            assert mount.commands[-1][0] > mount.commands[-5][0]
            mount.drop_reads = 3
            await until(ctl, lambda: ctl.sm.state is State.FAULT, max_cycles=50)
            assert ctl.sm.history[-1].cycle - ctl.link.last_good_cycle == 3
            assert "no fresh encoder reading for 3 cycles" in ctl.sm.fault_reason
            assert mount.stops >= 1  # entering FAULT commanded the stop
        finally:
            await ctl.close()
    run(main())
