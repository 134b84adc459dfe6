"""Controller.measure_star: star measurements taken by the cycle's own task, between two cycles."""

from __future__ import annotations

import asyncio
import time
from types import SimpleNamespace

import pytest

from drivers.base import CameraOffset, CameraStatus
from service.calibration.catalog import bright_stars
from service.control.cycle import Controller, DeviceClockTime
from service.control.targets import Sidereal
from service.control.states import State
from service.errors import StateError
from tests.fake_mount import FakeMount
from tests.unit.test_control_cycle import make_config, until


class CameraFakeMount(FakeMount):
    """The fake mount with a star camera that reports a fixed offset, and a log of every call."""

    def __init__(self, *args, **kw) -> None:
        super().__init__(*args, **kw)
        self.calls: list[tuple[str, float]] = []
        self.exposures: list[tuple[float, float]] = []
        self.sequence = 0

    async def read_encoders(self):
        self.calls.append(("read", time.monotonic()))
        return await super().read_encoders()

    async def command_position(self, l_deg, b_deg):
        self.calls.append(("command", time.monotonic()))
        return await super().command_position(l_deg, b_deg)

    async def camera_offset(self, star_l_deg, star_b_deg):
        self.calls.append(("camera", time.monotonic()))
        self.exposures.append((star_l_deg, star_b_deg))
        self.sequence += 1
        return CameraOffset(1.5, -2.5, CameraStatus.OK, self.sequence)


#: A fixed instant, so the sky is the same whenever the tests run (device clock = epoch + fake time).
EPOCH_UNIX_S = 1_780_000_000.0


def _visible_star():
    """A bright star high in the sky at EPOCH_UNIX_S, close to the fake mount's start (0, 0)."""
    place = lambda s: Sidereal(s.ra_deg, s.dec_deg, make_config().site).observed(EPOCH_UNIX_S)  # noqa: E731
    return max(bright_stars()[:300], key=lambda s: place(s).el_deg)


def _controller(mount) -> Controller:
    return Controller(mount, make_config(), time_source=DeviceClockTime(EPOCH_UNIX_S))


async def _track_a_star(ctl):
    """Have the started ``ctl`` track a star high in the sky, on target; returns the star."""
    star = _visible_star()
    await ctl.track(star.ra_deg, star.dec_deg, name=star.name)
    await until(ctl, lambda: ctl.sm.state is State.TRACKING and ctl.on_target)
    return star


async def _paused_on_a_star(ctl, *, by_name: bool = False):
    """Track a star with the started ``ctl``, then pause its cycle (the mount stays TRACKING it)
    so that the test plays the cycle's task; returns the future of one queued measurement (of
    the star by its name if ``by_name``) and the star."""
    star = await _track_a_star(ctl)
    task, ctl._task = ctl._task, None
    ctl._closing = True
    await task
    future = asyncio.get_running_loop().create_future()
    ctl._measurements.append(SimpleNamespace(payload=(star.name if by_name else None, True), future=future))
    return future, star


def test_measure_star_runs_between_cycles_and_returns_the_star_place():
    async def main():
        mount = CameraFakeMount()
        ctl = _controller(mount)
        await ctl.start()
        try:
            star = await _track_a_star(ctl)
            mount.calls.clear()
            m = await ctl.measure_star(camera=True, target_name=star.name)
            assert m.camera == CameraOffset(1.5, -2.5, CameraStatus.OK, 1)
            assert m.target_name == star.name
            # The camera was told the star's place at the instant of the first reading.
            assert mount.exposures == [(m.star_l_deg, m.star_b_deg)]
            l_now, b_now = ctl.target.true_lb(m.utc_unix_s)
            assert (l_now, b_now) == pytest.approx((m.star_l_deg, m.star_b_deg), abs=1e-9)
            # read, expose, read: with no command to the device in between.
            kinds = [k for k, _ in mount.calls]
            i = kinds.index("camera")
            assert kinds[i - 1] == "read" and kinds[i + 1] == "read"
            assert m.after.device_time_s >= m.before.device_time_s
            assert m.encoder_motion_arcsec == pytest.approx(0.0, abs=1e-6)
            # Half-way between two commands: the last command came well before the exposure.
            last_command = max(t for k, t in mount.calls[:i] if k == "command")
            assert mount.calls[i][1] - last_command >= 0.3 * ctl.period_s

            # Without a camera: one reading, no exposure.
            m2 = await ctl.measure_star(camera=False)
            assert m2.camera is None and m2.before == m2.after
        finally:
            await ctl.close()

    asyncio.run(main())


def test_measure_star_refuses_unless_tracking_the_named_star():
    async def main():
        mount = CameraFakeMount()
        ctl = _controller(mount)
        await ctl.start()
        try:
            with pytest.raises(StateError, match="needs the mount tracking a star"):
                await ctl.measure_star(camera=True)
            await ctl.slew_lb(2.0, 1.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            with pytest.raises(StateError, match="needs the mount tracking a star"):
                await ctl.measure_star(camera=False)
            star = _visible_star()
            await ctl.track(star.ra_deg, star.dec_deg, name=star.name)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING and ctl.on_target)
            with pytest.raises(StateError, match="not 'Another star'"):
                await ctl.measure_star(camera=False, target_name="Another star")
            assert mount.exposures == []
        finally:
            await ctl.close()
        with pytest.raises(StateError, match="not running"):
            await ctl.measure_star(camera=False)

    asyncio.run(main())


def test_measure_star_without_a_camera_says_so():
    async def main():
        mount = FakeMount()
        ctl = _controller(mount)
        await ctl.start()
        try:
            await _track_a_star(ctl)
            with pytest.raises(StateError, match="no star camera"):
                await ctl.measure_star(camera=True)
        finally:
            await ctl.close()

    asyncio.run(main())


def test_a_measurement_after_a_late_cycle_waits_for_the_axis_to_settle():
    """A command sent late is measured 0.3 periods after it went out, not at the half-way point."""
    async def main():
        mount = CameraFakeMount()
        ctl = _controller(mount)
        await ctl.start()
        try:
            future, _ = await _paused_on_a_star(ctl)
            period = ctl.period_s
            now = time.monotonic()
            # The tick was due 0.3 periods ago and its command went out just now: the half-way
            # point is only 0.15 periods away, too soon for the axis to be still on the setpoint.
            ctl._command_mono = now
            del mount.calls[:]
            await ctl._measure_between_cycles(now - 0.3 * period)
            assert ctl.metrics.measurements_deferred == 0
            assert future.done() and future.result().camera is not None
            first_read = mount.calls[0]
            assert first_read[0] == "read" and first_read[1] >= now + 0.3 * period
        finally:
            await ctl.close()
    asyncio.run(main())


def test_a_measurement_after_a_very_late_cycle_waits_for_the_next_one():
    """A command sent so late that settling would run into the next tick: measure a cycle later."""
    async def main():
        mount = CameraFakeMount()
        ctl = _controller(mount)
        future = asyncio.get_running_loop().create_future()
        ctl._measurements.append(SimpleNamespace(payload=(None, True), future=future))
        period = ctl.period_s
        now = time.monotonic()
        # Due 0.5 periods ago, command just now: settled only 0.8 periods into the cycle.
        ctl._command_mono = now
        await ctl._measure_between_cycles(now - 0.5 * period)
        assert ctl.metrics.measurements_deferred == 1
        assert len(ctl._measurements) == 1 and not future.done()  # still waiting, for the next cycle
        assert mount.calls == []  # nothing was read or exposed
    asyncio.run(main())


@pytest.mark.parametrize("why", ["reading held back", "not on target", "no fresh reading", "missed ticks"])
def test_a_measurement_the_machine_holds_back_waits_for_a_cycle_on_the_star(why):
    """A first reading that comes back after the next tick was due (the machine stood still in
    between) is not used: the axis stood on a setpoint for an earlier instant while the star
    moved on.  After a stall the setpoints take a few cycles to catch the star up (not on
    target), and the first cycle after missed ticks may send a command worked out before them;
    after a cycle that had to extrapolate the reading, whether it is on target is not known.  In
    each case the measurement waits for the next cycle, with the reason noted, and is then taken,
    not given up."""
    async def main():
        mount = CameraFakeMount()
        ctl = _controller(mount)
        await ctl.start()
        try:
            future, _ = await _paused_on_a_star(ctl, by_name=True)
            if why == "reading held back":
                mount.hold_next_read_s = 2.0 * ctl.period_s  # the command went out in time, the reading did not
            elif why == "not on target":
                ctl.on_target = False
            elif why == "no fresh reading":
                ctl._cycle_measured = False
            else:
                ctl._cycle_after_missed_ticks = True
            del mount.calls[:]
            now = time.monotonic()
            ctl._command_mono = now
            await ctl._measure_between_cycles(now)
            assert ctl.metrics.measurements_deferred == 1
            assert not future.done() and len(ctl._measurements) == 1  # waiting, not dropped
            # Nothing exposed; read only when the reading itself came too late.
            assert [k for k, _ in mount.calls] == (["read"] if why == "reading held back" else [])
            expected = {"reading held back": "came back after the next tick", "not on target": "not on the star"}
            assert expected.get(why, why) in ctl._measure_deferred_because

            ctl.on_target = ctl._cycle_measured = True  # the next cycle: on the star again
            ctl._cycle_after_missed_ticks = False
            del mount.calls[:]
            now = time.monotonic()
            ctl._command_mono = now
            await ctl._measure_between_cycles(now)
            assert ctl.metrics.measurements_deferred == 1
            assert future.done() and future.result().camera is not None and ctl._measurements == []
            assert [k for k, _ in mount.calls] == ["read", "camera", "read"]
        finally:
            await ctl.close()
    asyncio.run(main())
