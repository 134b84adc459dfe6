"""An in-memory mount for unit tests of the command cycle (the real device is the simulator).

Device time follows ``time.monotonic()``; the axes go straight to each position command (the
cycle's own profile limits the rates), and faults can be switched on and off.
"""

from __future__ import annotations

import time

from drivers.base import DeviceInfo, DeviceStatus, EncoderReading, FaultCode, StatusFlag
from service.errors import DeviceFaultError, LinkDownError, LinkTimeoutError


class FakeMount:
    def __init__(self, l_deg: float = 0.0, b_deg: float = 0.0) -> None:
        self.l_deg, self.b_deg = l_deg, b_deg
        self.t0 = time.monotonic()
        self.link_down = False
        self.frozen_time: float | None = None
        self.fault = FaultCode.NONE
        self.fault_cause = False
        self.commands: list[tuple[float, float]] = []
        self.stops = 0
        self.heartbeats = 0
        self.resets = 0
        self.moving = False
        self.connects = 0
        self.drop_reads = 0  # the next this many encoder reads time out (a late or lost reply)
        #: the next encoder read holds the caller's event loop this long (as a stalled machine
        #: would hold the cycle), and notes when it began in ``held_at``
        self.hold_next_read_s = 0.0
        self.held_at: float | None = None

    def _check(self) -> None:
        if self.link_down:
            raise LinkDownError("the fake link is down")

    def _time(self) -> float:
        return self.frozen_time if self.frozen_time is not None else time.monotonic() - self.t0

    async def connect(self) -> None:
        self.connects += 1
        self._check()

    async def close(self) -> None:
        pass

    async def read_encoders(self) -> EncoderReading:
        if self.hold_next_read_s:
            self.held_at = time.monotonic()
            time.sleep(self.hold_next_read_s)  # on purpose: blocking, the cycle itself is held
            self.hold_next_read_s = 0.0
        self._check()
        if self.drop_reads > 0:
            self.drop_reads -= 1
            raise LinkTimeoutError("no reply from the fake mount (dropped on purpose)")
        status = StatusFlag.READY
        if self.moving:
            status |= StatusFlag.MOVING_L
            self.moving = False
        if self.fault != FaultCode.NONE:
            status |= StatusFlag.FAULT
        return EncoderReading(self.l_deg, self.b_deg, self._time(), status, self.fault)

    async def command_position(self, l_deg: float, b_deg: float) -> None:
        self._check()
        if self.fault != FaultCode.NONE:
            raise DeviceFaultError("fault latched", code=int(self.fault))
        self.commands.append((l_deg, b_deg))
        self.moving = (l_deg, b_deg) != (self.l_deg, self.b_deg)
        self.l_deg, self.b_deg = l_deg, b_deg

    async def command_rate(self, l_deg_s: float, b_deg_s: float) -> None:
        self._check()

    async def stop(self) -> None:
        self._check()
        self.stops += 1

    async def read_status(self) -> DeviceStatus:
        self._check()
        return DeviceStatus(StatusFlag.READY, self.fault, self._time(), 1.0)

    async def reset_fault(self) -> None:
        self._check()
        if self.fault_cause:
            raise DeviceFaultError("the cause is still present", code=int(self.fault))
        self.resets += 1
        self.fault = FaultCode.NONE

    async def heartbeat(self) -> None:
        self._check()
        self.heartbeats += 1

    async def info(self) -> DeviceInfo:
        return DeviceInfo("fake", "FAKE", "1.0", 1 << 26, 1 << 26)


class ExchangeFakeMount(FakeMount):
    """The fake mount with the one-transaction cycle (drivers.base.CycleExchange).

    ``calls`` counts every transaction by name, so a test can check that a cycle is one
    request; ``refuse_next`` makes the next exchange refuse its command (a value out of limits).
    """

    supports_exchange = True

    def __init__(self, l_deg: float = 0.0, b_deg: float = 0.0) -> None:
        super().__init__(l_deg, b_deg)
        self.calls: dict[str, int] = {}
        self.exchanged: list = []  # the command of every exchange (None: heartbeat only)
        self.refuse_next = False

    def _count(self, name: str) -> None:
        self.calls[name] = self.calls.get(name, 0) + 1

    async def read_encoders(self) -> EncoderReading:
        self._count("read_encoders")
        return await super().read_encoders()

    async def command_position(self, l_deg: float, b_deg: float) -> None:
        self._count("command_position")
        await super().command_position(l_deg, b_deg)

    async def heartbeat(self) -> None:
        self._count("heartbeat")
        await super().heartbeat()

    async def exchange(self, command) -> EncoderReading:
        from drivers.base import CommandKind
        from service.errors import LimitError

        self._count("exchange")
        self._check()
        if command is not None and self.refuse_next:
            self.refuse_next = False
            raise LimitError("the fake mount refuses this command (on purpose)")
        if self.drop_reads > 0:
            self.drop_reads -= 1
            raise LinkTimeoutError("no reply from the fake mount (dropped on purpose)")
        self.exchanged.append(command)
        self.heartbeats += 1
        if command is not None and command.kind is not CommandKind.NONE:
            await FakeMount.command_position(self, command.l_deg, command.b_deg)
        return await FakeMount.read_encoders(self)
