"""The one-transaction cycle: each cycle is one request, carrying the command of the cycle before."""

from __future__ import annotations

import pytest

from drivers.base import CommandKind
from service.control.cycle import Controller
from service.control.states import State
from tests.fake_mount import ExchangeFakeMount, FakeMount
from tests.unit.test_control_cycle import make_config, run, until


def test_each_cycle_is_one_transaction_with_the_previous_cycles_command():
    async def main():
        mount = ExchangeFakeMount()
        ctl = Controller(mount, make_config())
        assert ctl.one_transaction
        await ctl.start()
        try:
            await ctl.slew_lb(2.0, -1.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            cycles_before, calls_before = ctl.metrics.cycles, dict(mount.calls)
            await until(ctl, lambda: ctl.metrics.cycles >= cycles_before + 50)
            await ctl.stop()
            cycles = ctl.metrics.cycles - cycles_before
            exchanges = mount.calls["exchange"] - calls_before["exchange"]
            # One exchange per cycle (a cycle or two may be in flight when the counts are taken) ...
            assert cycles - 2 <= exchanges <= cycles + 2
            # ... and no separate read, command or heartbeat while the mount moves and tracks.
            for name in ("read_encoders", "command_position", "heartbeat"):
                assert mount.calls.get(name, 0) == calls_before.get(name, 0), name
            # Each command went out in the transaction after the reading it was computed from,
            # so the axes arrived at the target one cycle later than with separate requests.
            kinds = {c.kind for c in mount.exchanged if c is not None}
            assert kinds == {CommandKind.POSITION}
            assert mount.commands[-1] == pytest.approx((2.0, -1.0), abs=1e-12)
            assert ctl.status()["link"]["one_transaction"] is True
        finally:
            await ctl.close()
    run(main())


def test_the_first_exchange_after_a_new_target_carries_no_stale_command():
    async def main():
        mount = ExchangeFakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await until(ctl, lambda: ctl.metrics.cycles >= 3)
            assert all(c is None for c in mount.exchanged)  # idle: heartbeat and encoders only
            n = len(mount.exchanged)
            await ctl.slew_lb(1.0, 1.0)
            await until(ctl, lambda: len(mount.exchanged) >= n + 3)
            # The cycle that took the request computed the first setpoint; it rides in the next one.
            first = mount.exchanged[n]
            assert first is None or first.kind is CommandKind.POSITION
            assert any(c is not None for c in mount.exchanged[n:n + 3])
        finally:
            await ctl.close()
    run(main())


def test_a_stop_discards_the_kept_command():
    async def main():
        mount = ExchangeFakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(30.0, 0.0)  # a long slew: commands every cycle
            await until(ctl, lambda: len([c for c in mount.exchanged if c is not None]) >= 5)
            await ctl.stop()
            n = len(mount.exchanged)
            assert ctl.sm.state in (State.STOPPING, State.IDLE)
            assert mount.stops >= 1
            await until(ctl, lambda: len(mount.exchanged) >= n + 5)
            # After the stop no setpoint is sent: the drive brakes on its own profile.
            assert all(c is None for c in mount.exchanged[n:])
        finally:
            await ctl.close()
    run(main())


def test_a_command_the_device_refuses_stops_the_mount():
    async def main():
        mount = ExchangeFakeMount()
        ctl = Controller(mount, make_config())
        await ctl.start()
        try:
            await ctl.slew_lb(5.0, 0.0)
            await until(ctl, lambda: len([c for c in mount.exchanged if c is not None]) >= 2)
            mount.refuse_next = True
            await until(ctl, lambda: ctl.sm.state in (State.STOPPING, State.IDLE))
            assert "refused" in ctl.sm.reason
            assert mount.stops >= 1
        finally:
            await ctl.close()
    run(main())


def test_one_lost_exchange_is_debounced_and_a_sustained_loss_faults():
    async def main():
        mount = ExchangeFakeMount()
        ctl = Controller(mount, make_config(fault_after_cycles=3))
        await ctl.start()
        try:
            await ctl.slew_lb(1.0, 0.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            extrapolated = ctl.metrics.extrapolated_readings
            mount.drop_reads = 1
            await until(ctl, lambda: mount.drop_reads == 0)
            await until(ctl, lambda: ctl.link.consecutive_bad == 0)
            assert ctl.sm.state is State.TRACKING
            assert ctl.metrics.extrapolated_readings == extrapolated + 1
            mount.drop_reads = 10
            await until(ctl, lambda: ctl.sm.state is State.FAULT)
            assert "3 cycles" in ctl.sm.fault_reason
        finally:
            await ctl.close()
    run(main())


def test_a_mount_without_the_exchange_keeps_separate_requests():
    async def main():
        mount = FakeMount()
        ctl = Controller(mount, make_config())
        assert not ctl.one_transaction
        await ctl.start()
        try:
            await ctl.slew_lb(1.0, 0.0)
            await until(ctl, lambda: ctl.sm.state is State.TRACKING)
            assert mount.commands[-1] == pytest.approx((1.0, 0.0), abs=1e-12)
            assert ctl.status()["link"]["one_transaction"] is False
        finally:
            await ctl.close()
    run(main())
