"""A periodic tick for the command cycle: a Linux timerfd on absolute CLOCK_MONOTONIC deadlines.

Why not ``asyncio.sleep``: the stdlib selector rounds every timeout up to a whole millisecond,
which makes a 100 Hz loop 1-2 ms late (docs/design.md section 7, measured).  A timerfd armed once
with an absolute start and a fixed interval fires on the kernel's own schedule (deadlines
``start + k * period``, never cumulative), and watching it with ``loop.add_reader`` wakes the
event loop within a few hundred microseconds even while it serves HTTP.

Reading the timerfd returns how many periods have expired since the last read: more than one
means the loop was too busy to run a cycle in time, and the ticks in between are *missed* (the
cycle does not try to catch up; it runs once, for the current deadline).  Lateness is measured
with ``time.monotonic()`` (the same clock as the timer) against the deadline of the tick.

**Waking early** (``spin_s``, ``cycle.spin_us``): a CPU with nothing to run sleeps, and waking it
costs time, on real hardware from its deeper idle states and above all in a virtual machine,
where the host must first run the halted virtual CPU again (measured on the 2-core test machine:
a bare timerfd loop at 100 Hz wakes 130 us late at the median, 270-300 us at p99).  With
``spin_s`` the timer fires that much before each deadline and the ticker then polls the clock
until the deadline itself, so the wake-up's cost is paid before the tick instead of after it:
the same bare loop then starts within a few microseconds of the deadline at the median and
within 140 us at p99 (``spin_s`` 300 us).  It costs ``spin_s`` of CPU time per period (3 % of one
core at 100 Hz with 300 us).  A wake-up later than ``spin_s`` (a busy CPU, the host's own
scheduling) is late by what exceeds it, and counted as before; and a process that polls can be
set aside while it polls, which is why the controller leaves it off unless configured.

``ctypes`` reaches ``timerfd_create``/``timerfd_settime`` in libc (``os.timerfd_*`` only exist
from Python 3.13).
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import math
import os
import time
from dataclasses import dataclass

CLOCK_MONOTONIC = 1
TFD_NONBLOCK = 0o4000
TFD_CLOEXEC = 0o2000000
TFD_TIMER_ABSTIME = 1


class _Timespec(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_nsec", ctypes.c_long)]


class _Itimerspec(ctypes.Structure):
    _fields_ = [("it_interval", _Timespec), ("it_value", _Timespec)]


_libc = None


def _lib():
    global _libc
    if _libc is None:
        name = ctypes.util.find_library("c") or "libc.so.6"
        lib = ctypes.CDLL(name, use_errno=True)
        lib.timerfd_create.argtypes = [ctypes.c_int, ctypes.c_int]
        lib.timerfd_create.restype = ctypes.c_int
        lib.timerfd_settime.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.POINTER(_Itimerspec),
                                        ctypes.POINTER(_Itimerspec)]
        lib.timerfd_settime.restype = ctypes.c_int
        _libc = lib
    return _libc


def _timespec(seconds: float) -> _Timespec:
    sec = math.floor(seconds)
    return _Timespec(int(sec), int(round((seconds - sec) * 1e9)))


@dataclass(frozen=True, slots=True)
class Tick:
    """One wake-up of the cycle."""

    index: int  # number of the period this tick belongs to (counts missed ones too)
    deadline_s: float  # time.monotonic() at which it was due
    woke_s: float  # time.monotonic() when the cycle got control
    missed: int  # periods that expired without a cycle since the previous tick

    @property
    def lateness_s(self) -> float:
        return self.woke_s - self.deadline_s


class TimerfdTicker:
    """Ticks at ``rate_hz`` on absolute deadlines; ``await ticker.next()`` waits for the next one.

    Use it from one task only, inside a running event loop; :meth:`close` releases the timer.
    """

    def __init__(self, rate_hz: float, spin_s: float = 0.0) -> None:
        if not math.isfinite(rate_hz) or rate_hz <= 0:
            raise ValueError(f"tick rate must be a positive number of hertz, got {rate_hz!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        if not math.isfinite(spin_s) or not 0.0 <= spin_s <= self.period_s / 4:
            raise ValueError(f"the early wake-up must be between 0 and a quarter of the period "
                             f"({self.period_s / 4 * 1e6:.0f} us), got {spin_s * 1e6!r} us")
        self.spin_s = float(spin_s)
        lib = _lib()
        fd = lib.timerfd_create(CLOCK_MONOTONIC, TFD_NONBLOCK | TFD_CLOEXEC)
        if fd < 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_create failed: {os.strerror(err)}")
        self._fd = fd
        self._loop: asyncio.AbstractEventLoop | None = None
        self._waiter: asyncio.Future | None = None
        self._expirations = 0
        self._index = -1
        self.start_s = 0.0
        self.total_missed = 0

    def start(self) -> None:
        """Arm the timer: the first deadline is one period from now (it fires ``spin_s`` before each)."""
        self._loop = asyncio.get_running_loop()
        self.start_s = time.monotonic() + self.period_s
        spec = _Itimerspec(_timespec(self.period_s), _timespec(self.start_s - self.spin_s))
        if _lib().timerfd_settime(self._fd, TFD_TIMER_ABSTIME, ctypes.byref(spec), None) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"timerfd_settime failed: {os.strerror(err)}")
        self._loop.add_reader(self._fd, self._on_readable)

    def _on_readable(self) -> None:
        try:
            data = os.read(self._fd, 8)
        except BlockingIOError:
            return
        self._expirations += int.from_bytes(data, "little")
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def next(self) -> Tick:
        """Wait for the next deadline (returns at once if one has already passed)."""
        if self._loop is None:
            self.start()
        if self._expirations == 0:
            self._waiter = self._loop.create_future()
            try:
                await self._waiter
            finally:
                self._waiter = None
        expired, self._expirations = self._expirations, 0
        self._index += expired
        missed = expired - 1
        self.total_missed += missed
        deadline = self.start_s + self._index * self.period_s
        woke = time.monotonic()
        if woke < deadline:  # woken early on purpose (spin_s): poll the clock up to the deadline
            monotonic = time.monotonic
            while woke < deadline:
                woke = monotonic()
        return Tick(self._index, deadline, woke, missed)

    def close(self) -> None:
        if self._fd >= 0:
            if self._loop is not None and not self._loop.is_closed():
                self._loop.remove_reader(self._fd)
            os.close(self._fd)
            self._fd = -1
        waiter = self._waiter
        if waiter is not None and not waiter.done():
            waiter.cancel()

    def __del__(self) -> None:  # pragma: no cover - safety net; close() is the normal path
        fd = getattr(self, "_fd", -1)
        if fd >= 0:
            try:
                os.close(fd)
            except OSError:
                pass
