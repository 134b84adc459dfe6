"""The command cycle: read encoders, demand, apply the pointing model, clamp, command, every tick.

One asyncio task, woken by a :class:`~service.control.ticker.TimerfdTicker` at the configured
rate (default 100 Hz) on absolute deadlines.  Each cycle:

1. takes the requests that arrived since the last cycle (new target, offset, stop, reset, a new
   pointing model): they all take effect here, at a cycle boundary, never half-way through;
2. reads both encoders through the :class:`~drivers.base.Mount` protocol; where the link offers
   it (:class:`~drivers.base.CycleExchange`: Modbus function 23, the ``CYC`` line) this one
   transaction also carries the command computed in the previous cycle and the heartbeat, so a
   cycle is one request and one reply;
3. checks the link and the drive: ``fault_after_cycles`` (at most 3) consecutive cycles without a
   fresh reading (a link error, or a reading whose device clock did not advance) go to FAULT; a
   drive fault (fault latched, stuck encoder, watchdog stop) goes to FAULT at once; entering
   FAULT commands a stop;
4. computes the demanded true position for this instant (the target half a cycle ahead, the
   middle of the time the command will hold, plus the offset) and checks the sky limits;
5. applies the active pointing model in reverse (true -> encoder command) and checks the axes;
6. moves the setpoint toward that command under the rate and acceleration limits;
7. writes the position command (or, with the one-transaction cycle, keeps it for the next
   cycle's transaction, aiming one period further ahead); sends the device heartbeat at its
   interval (the one-transaction cycle feeds the watchdog every cycle).

Requests come from the API on the same event loop; the cycle owns the mount, so no two
coroutines ever talk to the device at once.  Time for targets is UTC: from the wall clock for
real hardware, or from the device's clock for the simulator (whose clock may run fast).
"""

from __future__ import annotations

import asyncio
import functools
import logging
import math
import time
from dataclasses import dataclass, field

from drivers.base import (CameraOffset, CommandKind, CycleCommand, EncoderReading, FaultCode, Mount, StarCamera,
                          StatusFlag)
from service.config import ServiceConfig
from service.control import sky
from service.control.earth import earth_orientation_for
from service.control.ephemeris import Body, Satellite
from service.control.limits import AxisProfile, Limits, SunGuard, coordinated_limits
from service.control.metrics import CycleMetrics
from service.control.offsets import DIRECTIONS, SkyOffsets, offset_direction
from service.control.states import State, StateMachine
from service.control.targets import (RATE_STEP_S, Atmosphere, AwaitRise, AxisMotion, FixedAzEl, FixedLB, MountFrame,
                                     Sidereal, warn_if_dut1_unset, wrap180)
from service.control.ticker import TimerfdTicker
from service.errors import (ConvergenceError, DeviceFaultError, InputError, LimitError, LinkError, StateError,
                            XymountError)

log = logging.getLogger(__name__)

_MOVING = StatusFlag.MOVING_L | StatusFlag.MOVING_B
_DRIVE_FAULT_FLAGS = StatusFlag.FAULT | StatusFlag.WATCHDOG_STOP | StatusFlag.ENCODER_STALE
REQUEST_TIMEOUT_S = 3.0
#: During a coordinated slew an axis that hardly moves keeps this fraction of its limits, so it
#: can still follow a moving target (sidereal rates are far below 5% of any slew rate).
COORDINATION_FLOOR = 0.05
STATUS_CACHE_S = 0.1  # the cycle statistics in GET /status are at most this old
#: A star measurement, half-way through a hold, needs the command to have gone out at least this
#: part of a period before, for the axis to have reached it and be still.  After a cycle the
#: machine ran late it waits that long; if that is past LATEST_MEASURE_PERIODS into the period
#: (the next tick is near), it waits for the next cycle.
MIN_SETTLE_PERIODS = 0.3
LATEST_MEASURE_PERIODS = 0.75


class ParkPosition(FixedLB):
    """The park position: a fixed target whose arrival ends in PARKED."""

    def describe(self) -> dict:
        return super().describe() | {"given": "park"}


class WallClockTime:
    """UTC from the computer's clock (real hardware; keep it disciplined by NTP or PTP)."""

    name = "wall clock"

    def utc_unix_s(self, reading: EncoderReading | None) -> float:
        return time.time()


class DeviceClockTime:
    """UTC from the device's clock: ``epoch + device_time_s`` (the simulator, possibly fast).

    With no ``epoch_unix_s`` the epoch is set by the first reading: the device clock's zero is
    then the wall-clock time that reading arrived minus its device time.
    """

    name = "device clock"

    def __init__(self, epoch_unix_s: float | None = None, speed: float = 1.0) -> None:
        self.epoch_unix_s = None if epoch_unix_s is None else float(epoch_unix_s)
        self.speed = float(speed)  # device seconds per real second (reported in /status)

    def utc_unix_s(self, reading: EncoderReading | None) -> float:
        if reading is None:
            return time.time()
        if self.epoch_unix_s is None:
            self.epoch_unix_s = time.time() - reading.device_time_s
        return self.epoch_unix_s + reading.device_time_s


@dataclass
class ActiveModel:
    """The pointing model in force, with the database identity it came from."""

    model: object | None  # a PointingModel, or None: encoder = true
    id: int | None = None
    name: str | None = None

    def describe(self) -> dict | None:
        if self.model is None:
            return None
        return {"id": self.id, "name": self.name}


class _HeldBack(Exception):
    """A star measurement the machine held back past its moment: it waits for the next cycle."""


@dataclass
class _Request:
    kind: str
    payload: object = None
    future: asyncio.Future | None = None


@dataclass
class _Demand:
    true_l_deg: float = math.nan
    true_b_deg: float = math.nan
    command_l_deg: float = math.nan
    command_b_deg: float = math.nan
    setpoint_l_deg: float = math.nan
    setpoint_b_deg: float = math.nan
    rate_l_deg_s: float = 0.0
    rate_b_deg_s: float = 0.0


@dataclass
class LinkHealth:
    ok: bool = False
    errors: int = 0
    consecutive_bad: int = 0
    last_error: str | None = None
    last_good_mono_s: float = field(default_factory=time.monotonic)
    last_good_cycle: int = -1


@dataclass(frozen=True)
class StarMeasurement:
    """One measurement of the tracked star, taken between two cycles (see Controller.measure_star).

    ``before``/``after`` are the encoder readings that bracket the exposure (the same reading
    when there is no camera); ``star_l_deg``/``star_b_deg`` the star's true (observed) place at
    ``utc_unix_s``, the device time of ``before``; ``camera`` the exposure, or None.
    """

    target_name: str
    before: EncoderReading
    after: EncoderReading
    utc_unix_s: float
    star_l_deg: float
    star_b_deg: float
    camera: CameraOffset | None

    @property
    def encoder_l_deg(self) -> float:
        return 0.5 * (self.before.l_deg + self.after.l_deg)

    @property
    def encoder_b_deg(self) -> float:
        return 0.5 * (self.before.b_deg + self.after.b_deg)

    @property
    def encoder_motion_arcsec(self) -> float:
        """How far the encoders moved during the exposure (on the sky): the axis should hold still."""
        return Controller._encoder_error_arcsec(self.after, self.before.l_deg, self.before.b_deg)


class Controller:
    """The command cycle and everything it owns: mount, state, target, model, metrics."""

    def __init__(self, mount: Mount, config: ServiceConfig, *, time_source=None) -> None:
        self.mount = mount
        self.config = config
        self.rate_hz = config.cycle.rate_hz
        self.period_s = 1.0 / self.rate_hz
        # --- issue 13: the mount kind, the air, the Earth's orientation, offsets on the sky ---
        self.frame = MountFrame(config.mount, config.site.latitude_deg)
        self.limits = Limits(config.axes, config.limits, self.frame, config.site.latitude_deg)
        self.atmosphere = Atmosphere(config.site)
        self.eop = earth_orientation_for(config.site)
        self.offsets = SkyOffsets()
        self._offsets_utc: float | None = None
        self._sun = self.new_sun_guard()  # the cycle's own (worker threads make theirs)
        self._can_feed_forward = callable(getattr(mount, "command_track", None))
        self._feed_forward = False  # chosen per target (see _apply)
        self._parking = False
        # The setpoint trajectory the axes follow now, as (l, b, l rate, b rate, device time):
        # what the following error is measured against.
        self._setpoint_ref: tuple[float, float, float, float, float] | None = None
        # One transaction per cycle: the command computed from this cycle's reading goes out in
        # the next cycle's transaction (with its setpoint trajectory), and the last one sent.
        self._pending: tuple[CycleCommand, tuple] | None = None
        self._sent_ref: tuple[float, float, float, float, float] | None = None
        self._readback = None
        self._sky_cache = None
        self._prev_utc: float | None = None
        warn_if_dut1_unset(config.site)
        self.time_source = time_source or WallClockTime()
        self.sm = StateMachine()
        self.metrics = CycleMetrics()
        self.link = LinkHealth()
        self.active = ActiveModel(None)
        self.target = None
        self.encoder: EncoderReading | None = None
        self.encoder_mono_s = 0.0
        self.demand = _Demand()
        self.cycle_index = -1  # the number of the cycle running (0, 1, 2, ... as run)
        self.tick_index = -1  # the timer period it runs in (counts missed ticks too)
        self.on_target = False
        self._settled_cycles = 0
        self._new_target = False
        self._profile_continuous = False
        self.following_error_arcsec = math.inf
        self.target_error_arcsec = math.inf
        self._stop_sent = False
        self._write_failures = 0
        self._at_rest_cycles = 0
        self._last_heartbeat_mono = 0.0
        self._device_dt_s = self.period_s
        self._prev_command: tuple[float, float] | None = None
        self._velocity_deg_s = (0.0, 0.0)  # of the encoders, from the last two good readings
        self._read_bad = False  # this cycle's reading did not come (debounce)
        self._exchanged = False  # this cycle's reading came in a cycle transaction
        self._command_mono = -math.inf  # time.monotonic() when the last command (any kind) went out
        self._read_link_failed = False  # ... because of a link error
        self._prev_demand_utc = 0.0
        self._profile_l = AxisProfile(config.axes.L.max_rate_deg_s, config.axes.L.max_accel_deg_s2)
        self._profile_b = AxisProfile(config.axes.B.max_rate_deg_s, config.axes.B.max_accel_deg_s2)
        self._requests: list[_Request] = []
        self._measurements: list[_Request] = []
        self._measure_deferred_because = ""  # why the latest measurement waited for the next cycle
        self._cycle_measured = False  # whether the latest cycle had a fresh reading (not extrapolated)
        self._cycle_after_missed_ticks = False  # whether ticks were missed before the latest cycle
        self._ticker: TimerfdTicker | None = None
        self._task: asyncio.Task | None = None
        self._closing = False
        self._status_cache: tuple[float, dict] | None = None
        self._park_override: tuple[float, float] | None = None  # a park position set at run time
        #: Called after every cycle with (tick, work_s), the tick a ticker.Tick: the controller
        #: process's snapshots.
        self.on_cycle = None

    @property
    def early_wake_s(self) -> float:
        """How long before each tick the cycle wakes to poll the clock (``cycle.spin_us``), at
        most a quarter of the period."""
        return min(self.config.cycle.spin_us * 1e-6, self.period_s / 4)

    # --- life cycle ---------------------------------------------------------------------------
    async def start(self) -> None:
        """Start ticking (the mount must be connected, or the cycle goes to FAULT at once)."""
        if self._task is not None:
            return
        self._ticker = TimerfdTicker(self.rate_hz, self.early_wake_s)
        self._ticker.start()
        self.link.last_good_mono_s = time.monotonic()
        self._task = asyncio.get_running_loop().create_task(self._run(), name="xymount-command-cycle")

    async def close(self) -> None:
        """Stop ticking; a moving mount is told to stop first (best effort)."""
        task, self._task = self._task, None
        if task is not None:
            # Let the cycle finish its current transaction (cancelling one half-way confuses the
            # link); cancel only if it does not stop within a second.
            self._closing = True
            try:
                await asyncio.wait_for(asyncio.shield(task), 1.0)
            except asyncio.TimeoutError:
                task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        if self.sm.state in (State.SLEWING, State.TRACKING, State.WAITING, State.STOPPING):
            try:
                await self.mount.stop()
            except XymountError as exc:
                log.warning("could not stop the mount while shutting down: %s", exc)
        if self._ticker is not None:
            self._ticker.close()
            self._ticker = None
        for request in self._requests + self._measurements:
            if request.future is not None and not request.future.done():
                request.future.set_exception(StateError("the command cycle stopped"))
        self._requests.clear()
        self._measurements.clear()

    @property
    def running(self) -> bool:
        return self._task is not None and not self._task.done()

    @property
    def has_star_camera(self) -> bool:
        return isinstance(self.mount, StarCamera)

    async def _run(self) -> None:
        ticker = self._ticker
        assert ticker is not None
        while not self._closing:
            tick = await ticker.next()
            # Cycles are counted as run (a missed tick is not a cycle), so "FAULT within 3 cycles"
            # means three readings, however late the machine let them happen.
            self.cycle_index = self.metrics.cycles
            self.tick_index = tick.index
            self.metrics.missed_ticks += tick.missed
            self._cycle_after_missed_ticks = tick.missed > 0
            if tick.missed >= 5:
                log.warning("the machine did not run the controller for about %.0f ms (%d ticks missed); "
                            "consider cycle.realtime_priority", tick.missed * self.period_s * 1e3, tick.missed)
            self.metrics.lateness.add(tick.lateness_s)
            start = time.monotonic()
            try:
                await self._cycle(start)
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # a bug must not kill the cycle silently
                log.exception("internal error in the command cycle")
                await self._enter_fault(f"internal error in the command cycle: {type(exc).__name__}: {exc}")
            elapsed = time.monotonic() - start
            self.metrics.stages["total"].add(elapsed)
            self.metrics.cycles += 1
            if elapsed > self.period_s:
                self.metrics.overruns += 1
            if self.on_cycle is not None:
                self.on_cycle(tick, elapsed)
            if self._measurements:
                await self._measure_between_cycles(tick.deadline_s)

    # --- the cycle ----------------------------------------------------------------------------
    async def _cycle(self, t0: float) -> None:
        await self._take_requests()
        stages = self.metrics.stages

        self._read_bad = self._read_link_failed = self._exchanged = False
        reading = await self._read()
        t1 = time.monotonic()
        stages["read"].add(t1 - t0)
        state = self.sm.state
        measured = reading is not None
        self._cycle_measured = measured
        if reading is None and self._read_bad and state is not State.FAULT and self.encoder is not None:
            # The debounce: a reading that did not come (late reply, lost frame) is replaced by
            # one extrapolated from the last good ones, so the trajectory goes on; FAULT only
            # after fault_after_cycles bad cycles in a row (see _bad_reading).
            reading = self._extrapolate()

        if reading is not None and state in (State.SLEWING, State.TRACKING, State.WAITING):
            # After a link error the command would wait out the same timeout: send it next cycle.
            await self._drive(reading, t1, measured=measured, send=not self._read_link_failed)
        elif measured and state is State.STOPPING:
            await self._stopping(reading)

        now = time.monotonic()
        if self._read_link_failed:
            pass  # the heartbeat goes with the next good cycle (well inside the drive's watchdog)
        elif self._exchanged:
            self._last_heartbeat_mono = now  # the cycle transaction fed the watchdog
        elif now - self._last_heartbeat_mono >= self.config.cycle.heartbeat_interval_s:
            self._last_heartbeat_mono = now
            try:
                await self.mount.heartbeat()
            except DeviceFaultError as exc:
                await self._enter_fault(f"drive fault: {exc}")
            except LinkError as exc:
                self._link_failed(f"link error on the heartbeat: {exc}")

    @property
    def one_transaction(self) -> bool:
        """True when each cycle is one transaction (the link offers it, see drivers.base.CycleExchange)."""
        return bool(getattr(self.mount, "supports_exchange", False))

    async def _read(self) -> EncoderReading | None:
        """Read the encoders and judge the link and the drive; None if there is no fresh reading.

        With the one-transaction cycle the same request carries the command kept from the last
        cycle, and the heartbeat.
        """
        pending, self._pending = self._pending, None
        exchange = self.one_transaction
        try:
            if exchange:
                reading = await self.mount.exchange(pending[0] if pending is not None else None)
                self._exchanged = True
                # The command in force until this latch is the one sent before this transaction.
                self._setpoint_ref = self._sent_ref
                if pending is not None:
                    self._sent_ref = pending[1]
                    self._command_mono = time.monotonic()
            else:
                reading = await self.mount.read_encoders()
        except DeviceFaultError as exc:
            self.link.ok = True
            await self._enter_fault(f"drive fault: {exc}")
            return None
        except LimitError as exc:  # the device refused the command that rode in the transaction
            self.link.ok = True
            await self._begin_stop(f"the device refused the command: {exc}")
            return None
        except LinkError as exc:  # counted by the debounce, command or not
            await self._bad_reading(f"link error: {exc}", link_error=True)
            return None
        if reading.fault != FaultCode.NONE or reading.status & _DRIVE_FAULT_FLAGS:
            self.link.ok = True
            self.encoder, self.encoder_mono_s = reading, time.monotonic()
            name = reading.fault.name if reading.fault != FaultCode.NONE else _flag_names(reading.status)
            await self._enter_fault(f"drive fault: the device reports {name}")
            return None
        previous = self.encoder
        if previous is not None and reading.device_time_s <= previous.device_time_s:
            self.metrics.stale_readings += 1
            await self._bad_reading("stale encoder data: the device clock did not advance "
                                    f"({reading.device_time_s:.6f} s)")
            return None
        if previous is not None:
            self._device_dt_s = min(max(reading.device_time_s - previous.device_time_s, 0.0), 1.0)
            gap = reading.device_time_s - previous.device_time_s
            if 0.0 < gap <= 1.0:
                self._velocity_deg_s = ((reading.l_deg - previous.l_deg) / gap, (reading.b_deg - previous.b_deg) / gap)
        self.encoder, self.encoder_mono_s = reading, time.monotonic()
        self.link.ok = True
        self.link.consecutive_bad = 0
        self.link.last_good_mono_s = self.encoder_mono_s
        self.link.last_good_cycle = self.cycle_index
        return reading

    def _extrapolate(self) -> EncoderReading:
        """The reading the device would have given: the last good one moved on at its rate."""
        last = self.encoder
        dt = self.link.consecutive_bad * self._device_dt_s
        vl, vb = self._velocity_deg_s
        self.metrics.extrapolated_readings += 1
        return EncoderReading(last.l_deg + vl * dt, last.b_deg + vb * dt, last.device_time_s + dt,
                              last.status, last.fault)

    async def _bad_reading(self, reason: str, link_error: bool = False) -> None:
        self._read_bad = True
        self._read_link_failed = self._read_link_failed or link_error
        self._link_failed(reason, link_error)
        if self.sm.state is not State.FAULT:
            log.warning("cycle %d: no fresh reading (%d in a row): %s", self.cycle_index, self.link.consecutive_bad,
                        reason)
        link = self.link
        # One late reply (a busy machine) is not a fault; a device silent for N cycles is.  Each
        # read is bounded by the link timeout, so N cycles take at most N * (period + timeout).
        if self.sm.state is not State.FAULT and link.consecutive_bad >= self.config.cycle.fault_after_cycles:
            await self._enter_fault(f"{reason} (no fresh encoder reading for {link.consecutive_bad} cycles)")

    def _link_failed(self, reason: str, link_error: bool = True) -> None:
        if link_error:
            self.metrics.link_errors += 1
            self.link.errors += 1
            self.link.ok = False
        self.link.consecutive_bad += 1
        self.link.last_error = reason

    async def _enter_fault(self, reason: str) -> None:
        if self.sm.state is State.FAULT:
            return
        log.error("FAULT: %s", reason)
        self.sm.go(State.FAULT, reason, self.cycle_index)
        self.target = None
        self.on_target = False
        self._pending = None
        try:
            await self.mount.stop()
        except XymountError as exc:
            log.warning("the stop command after the fault did not reach the device: %s", exc)

    async def _drive(self, reading: EncoderReading, t1: float, *, measured: bool = True, send: bool = True) -> None:
        stages = self.metrics.stages
        target = self.target
        utc = self.time_source.utc_unix_s(reading)
        dt = self._device_dt_s if isinstance(self.time_source, DeviceClockTime) else self.period_s
        # The profile steps by the target time that really passed since the last cycle, so a
        # late or early cycle moves the setpoint along the target's path instead of jolting it.
        prev, self._prev_utc = self._prev_utc, utc
        if self._feed_forward:
            # A trajectory command (position and velocity) is aimed one nominal period ahead.
            lead = self.period_s * getattr(self.time_source, "speed", 1.0)
        else:
            # Position commands make a staircase: aiming at the middle of the coming cycle halves
            # its worst error.  With one transaction per cycle the command goes out with the next
            # cycle's reading, and holds for the period after that.
            lead = (1.5 if self.one_transaction else 0.5) * dt
        dt = min(max(utc - prev, 0.0), 1.0) if prev is not None else dt
        if self._offsets_utc is not None:
            self.offsets.advance(min(max(utc - self._offsets_utc, 0.0), 1.0))
        self._offsets_utc = utc
        try:
            if self._feed_forward:
                true_l, true_b, rate_l, rate_b = self._demand_state(target, utc + lead, lead)
            else:
                true_l, true_b = self._demand_position(target, utc + lead, lead)
                rate_l = rate_b = 0.0
        except XymountError as exc:
            await self._begin_stop(f"the target cannot be computed: {exc}")
            return
        problem = self.limits.sky_violation(true_l, true_b)
        if problem is None and self._feed_forward and target.moving:
            problem = self.limits.rate_violation(rate_l, rate_b)
        if problem is None:
            problem = self._sun_problem(true_l, true_b, utc)
        t2 = time.monotonic()
        stages["target"].add(t2 - t1)
        if problem:
            await self._begin_stop(_limit_words(target, problem))
            return

        model = self.active.model
        try:
            cmd_l, cmd_b = model.reverse_point(true_l, true_b) if model is not None else (true_l, true_b)
        except ConvergenceError as exc:
            await self._begin_stop(f"the pointing model cannot reach the target: {exc}")
            return
        t3 = time.monotonic()
        stages["model"].add(t3 - t2)

        problem = self.limits.axis_violation(cmd_l, cmd_b)
        if problem:
            await self._begin_stop(_limit_words(target, problem))
            return
        pl, pb = self._profile_l, self._profile_b
        if self._new_target:
            self._new_target = False
            self._prev_command = None
            if not self._profile_continuous:
                pl.reset(reading.l_deg)
                pb.reset(reading.b_deg)
            (rl, al), (rb, ab) = coordinated_limits(
                (cmd_l - pl.position, cmd_b - pb.position),
                (pl.max_rate, pb.max_rate), (pl.max_accel, pb.max_accel), COORDINATION_FLOOR)
            pl.rate_limit, pl.accel_limit, pb.rate_limit, pb.accel_limit = rl, al, rb, ab
        if not self._feed_forward:
            # Position commands: the rate the profile matches is the commands' own (the model included).
            span = utc + lead - self._prev_demand_utc
            if target.moving and self._prev_command is not None and span > 0.0:
                rate_l = (cmd_l - self._prev_command[0]) / span
                rate_b = (cmd_b - self._prev_command[1]) / span
            else:
                rate_l = rate_b = 0.0
        self._prev_command = (cmd_l, cmd_b)
        self._prev_demand_utc = utc + lead
        sp_l = pl.step(cmd_l, rate_l, dt)
        sp_b = pb.step(cmd_b, rate_b, dt)
        # The setpoint never leaves the travel, even when a late cycle makes the profile overshoot.
        axes = self.config.axes
        if not axes.L.min_deg <= sp_l <= axes.L.max_deg:
            sp_l = pl.position = min(max(sp_l, axes.L.min_deg), axes.L.max_deg)
            pl.velocity = 0.0
        if not axes.B.min_deg <= sp_b <= axes.B.max_deg:
            sp_b = pb.position = min(max(sp_b, axes.B.min_deg), axes.B.max_deg)
            pb.velocity = 0.0
        t4 = time.monotonic()
        stages["limits"].add(t4 - t3)

        if self._feed_forward:
            new_ref = (sp_l - pl.velocity * lead, sp_b - pb.velocity * lead, pl.velocity, pb.velocity,
                       reading.device_time_s)
        else:
            new_ref = (sp_l, sp_b, 0.0, 0.0, reading.device_time_s)
        exchange = self.one_transaction
        try:
            if not send:
                pass
            elif exchange:
                # Sent with the next cycle's reading.  A trajectory refers to the latch it was
                # computed from, so only a real reading's command is kept (not an extrapolated one).
                if measured:
                    kind = CommandKind.TRACK if self._feed_forward else CommandKind.POSITION
                    self._pending = (CycleCommand(kind, *new_ref[:4]), new_ref)
            elif self._feed_forward:
                await self.mount.command_track(*new_ref[:4])
                self._command_mono = time.monotonic()
            else:
                await self.mount.command_position(sp_l, sp_b)
                self._command_mono = time.monotonic()
        except DeviceFaultError as exc:
            await self._enter_fault(f"drive fault: {exc}")
            return
        except LimitError as exc:
            await self._begin_stop(f"the device refused the command: {exc}")
            return
        except LinkError as exc:
            self._link_failed(f"link error on the position command: {exc}")
            self._write_failures += 1
            if self._write_failures >= self.config.cycle.fault_after_cycles:
                await self._enter_fault(f"link error: {self._write_failures} position commands in a row failed ({exc})")
            return
        if not exchange:
            self._write_failures = 0
            stages["write"].add(time.monotonic() - t4)
        d = self.demand
        # The previous cycle's setpoint trajectory, at this reading's time: where the axes should be now.
        ref = self._setpoint_ref
        if not measured:
            pass  # an extrapolated reading says nothing about the following error
        elif ref is not None:
            since = reading.device_time_s - ref[4]
            self.following_error_arcsec = self._encoder_error_arcsec(reading, ref[0] + ref[2] * since,
                                                                     ref[1] + ref[3] * since)
        else:
            self.following_error_arcsec = math.inf
        if not exchange:
            self._setpoint_ref = new_ref  # sent now: the axes follow it from here
        error = self.following_error_arcsec
        d.true_l_deg, d.true_b_deg, d.command_l_deg, d.command_b_deg = true_l, true_b, cmd_l, cmd_b
        d.setpoint_l_deg, d.setpoint_b_deg = sp_l, sp_b
        d.rate_l_deg_s, d.rate_b_deg_s = rate_l, rate_b
        if not measured:
            return  # arrival and the other state changes are judged on real readings

        # Arrived: the setpoint has reached the command, and the encoders agree within the window.
        close = pl.at(cmd_l) and pb.at(cmd_b) and error <= self.config.cycle.settle_arcsec
        self._settled_cycles = self._settled_cycles + 1 if close else 0
        self.on_target = self._settled_cycles >= self.config.cycle.settle_cycles
        # How far the axes are from the target itself now (the command one lead back along its rate).
        self.target_error_arcsec = self._encoder_error_arcsec(reading, cmd_l - rate_l * lead, cmd_b - rate_b * lead)
        if self.sm.state is State.TRACKING and math.isfinite(error):
            self.metrics.following.add(error)
            self.metrics.target_error.add(self.target_error_arcsec)
        await self._after_step(target, utc)

    async def _after_step(self, target, utc: float) -> None:
        """State changes that follow from this cycle: arrived, waiting for a rise, risen, parked."""
        state = self.sm.state
        if isinstance(target, AwaitRise):
            if not target.risen(utc):
                if state is State.SLEWING and self.on_target:
                    self.sm.go(State.WAITING, f"at the rise point of {target.name or 'the target'}, waiting for it to "
                               f"rise at {sky.iso_utc(target.rise_utc_unix_s)} (in {target.rise_utc_unix_s - utc:.0f} s)",
                               self.cycle_index)
                return
            if state is State.WAITING:
                self._settled_cycles = 0
                self.on_target = False
                self.sm.go(State.SLEWING, f"{target.name or 'the target'} has risen: acquiring it", self.cycle_index)
                return
        if state is State.SLEWING and self.on_target:
            pl, pb = self._profile_l, self._profile_b
            pl.rate_limit, pl.accel_limit = pl.max_rate, pl.max_accel
            pb.rate_limit, pb.accel_limit = pb.max_rate, pb.max_accel
            if self._parking:
                await self._begin_stop(f"parked at L {target.l_deg:.4f}, B {target.b_deg:.4f} deg", keep_parking=True)
                return
            what = "tracking" if target.moving else "holding"
            self.sm.go(State.TRACKING, f"on target, {what}", self.cycle_index)

    def _demand_state(self, target, utc: float, ahead_s: float) -> tuple[float, float, float, float]:
        """The target plus every offset at ``utc``: mount angles (deg) and their rates (deg/s)."""
        off = self.offsets
        if not off.on_sky:
            p, s, rp, rs = target.true_state(utc)
        else:
            h = RATE_STEP_S
            p1, s1 = self._offset_place(target, utc - h, ahead_s - h)
            p, s = self._offset_place(target, utc, ahead_s)
            p2, s2 = self._offset_place(target, utc + h, ahead_s + h)
            rp, rs = wrap180(p2 - p1) / (2.0 * h), (s2 - s1) / (2.0 * h)
        return p + off.dl_arcsec / 3600.0, s + off.db_arcsec / 3600.0, rp, rs

    def _demand_position(self, target, utc: float, ahead_s: float) -> tuple[float, float]:
        """The target plus every offset at ``utc``: mount angles (deg) only."""
        off = self.offsets
        p, s = self._offset_place(target, utc, ahead_s) if off.on_sky else target.true_lb(utc)
        return p + off.dl_arcsec / 3600.0, s + off.db_arcsec / 3600.0

    def _offset_place(self, target, utc: float, ahead_s: float) -> tuple[float, float]:
        off = self.offsets
        az, el = target.horizon(utc)
        ra_rate, dec_rate = off.rates_arcsec_s()
        a, e = math.radians(az), math.radians(el)
        vec = (math.cos(e) * math.cos(a), -math.cos(e) * math.sin(a), math.sin(e))
        vec = offset_direction(vec, self.config.site.latitude_deg, off.dra_arcsec + ra_rate * ahead_s,
                               off.ddec_arcsec + dec_rate * ahead_s, off.daz_arcsec, off.del_arcsec)
        return self.frame.from_vector(*vec)

    def new_sun_guard(self) -> SunGuard:
        """A Sun rule with its own ephemeris cache (one per thread that uses it)."""
        return SunGuard(Body("sun", self.config.site, atmosphere=self.atmosphere, eop=self.eop), self.frame,
                        self.config.limits)

    def sky_problem(self, l_deg: float, b_deg: float, utc: float | None = None, *, margin_deg: float = 0.0,
                    sun: SunGuard | None = None) -> str | None:
        """Why a true position may not be used now: the sky limits (with the horizon mask) or the Sun.
        Called from another thread, pass that thread's own ``sun`` (:meth:`new_sun_guard`)."""
        utc = self._now_utc() if utc is None else utc
        return self.limits.sky_violation(l_deg, b_deg) or (sun or self._sun).problem(l_deg, b_deg, utc, margin_deg)

    def _sun_problem(self, l_deg: float, b_deg: float, utc: float, margin_deg: float = 0.0) -> str | None:
        return self._sun.problem(l_deg, b_deg, utc, margin_deg)

    @staticmethod
    def _encoder_error_arcsec(reading: EncoderReading, l_deg: float, b_deg: float) -> float:
        dl = (reading.l_deg - l_deg) * 3600.0 * math.cos(math.radians(b_deg))
        db = (reading.b_deg - b_deg) * 3600.0
        return math.hypot(dl, db)

    async def _begin_stop(self, reason: str, *, keep_parking: bool = False) -> None:
        log.info("stopping: %s", reason)
        if not keep_parking:
            self._parking = False
        self.sm.go(State.STOPPING, reason, self.cycle_index)
        self.target = None
        self.on_target = False
        self._pending = None
        self._stop_sent = False
        self._at_rest_cycles = 0
        await self._stopping(self.encoder)

    async def _stopping(self, reading: EncoderReading | None) -> None:
        if not self._stop_sent:
            try:
                await self.mount.stop()
                self._stop_sent = True
            except DeviceFaultError as exc:
                await self._enter_fault(f"drive fault: {exc}")
                return
            except LinkError as exc:
                await self._bad_reading(f"link error on the stop command: {exc}", link_error=True)
                return
            return
        if reading is not None and not reading.status & _MOVING:
            self._at_rest_cycles += 1
            if self._at_rest_cycles >= 2:
                self._profile_l.reset(reading.l_deg)
                self._profile_b.reset(reading.b_deg)
                if self._parking:
                    self._parking = False
                    self.sm.go(State.PARKED, self.sm.reason, self.cycle_index)
                else:
                    self.sm.go(State.IDLE, f"at rest ({self.sm.reason})", self.cycle_index)
        else:
            self._at_rest_cycles = 0

    # --- requests (applied at the next cycle boundary) ------------------------------------------
    async def _take_requests(self) -> None:
        requests, self._requests = self._requests, []
        for request in requests:
            try:
                result = await self._apply(request)
            except XymountError as exc:
                if request.future is not None and not request.future.done():
                    request.future.set_exception(exc)
                continue
            if request.future is not None and not request.future.done():
                request.future.set_result(result)

    async def _apply(self, request: _Request):
        kind = request.kind
        if kind == "model":
            self.active = request.payload
            self.metrics.model_swaps += 1
            self._settled_cycles = 0
            return {"cycle": self.cycle_index}
        if kind in ("target", "move_axis"):
            self.sm.require_motion_allowed()
            target = request.payload
            self._profile_continuous = self.sm.state in (State.SLEWING, State.TRACKING, State.WAITING)
            if not self._profile_continuous:
                self.demand = _Demand()
                self._setpoint_ref = self._sent_ref = None
                self._prev_utc = None
            self.target = target
            if kind == "target":
                self.offsets = SkyOffsets()
            self._parking = isinstance(target, ParkPosition)
            # Trajectory commands (velocity feed-forward) for the fast movers; stars, bodies and
            # fixed targets keep position commands, whose hold between two cycles the star
            # measurements of a calibration run rely on (docs/tracking.md).
            self._feed_forward = self._can_feed_forward and isinstance(target, (Satellite, AwaitRise, AxisMotion))
            self._new_target = kind == "target" or not self._profile_continuous
            self._settled_cycles = 0
            self.on_target = False
            words = "parking at" if self._parking else "slewing to"
            self.sm.go(State.SLEWING, f"{words} {_target_words(target)}", self.cycle_index)
            return {"cycle": self.cycle_index}
        if kind == "offset":
            self.offsets.dl_arcsec, self.offsets.db_arcsec = request.payload
            return self._offsets_changed("moving to the new offset")
        if kind == "sky_offset":
            for key, value in request.payload.items():
                setattr(self.offsets, key, float(value))
            return self._offsets_changed("moving to the new offset")
        if kind == "guide":
            direction, duration_s, rate = request.payload
            self.offsets.guide(direction, duration_s, rate)
            return {"cycle": self.cycle_index, "direction": direction, "duration_s": duration_s,
                    "rate_arcsec_s": rate, "move_arcsec": rate * duration_s}
        if kind == "unpark":
            if self.sm.state is not State.PARKED:
                return {"cycle": self.cycle_index, "message": f"the mount is not parked (it is {self.sm.state.value})"}
            self.sm.go(State.IDLE, "unparked", self.cycle_index)
            return {"cycle": self.cycle_index, "message": "unparked"}
        if kind == "environment":
            self.atmosphere.update(**request.payload)
            return {"cycle": self.cycle_index, "environment": self.atmosphere.describe()}
        if kind == "stop":
            # A stop always reaches the device, whatever the service believes the axes are doing.
            if self.sm.state in (State.FAULT, State.IDLE):
                await self.mount.stop()
                return {"cycle": self.cycle_index}
            await self._begin_stop(request.payload or "stop requested")
            return {"cycle": self.cycle_index}
        if kind == "reset":
            return await self._reset()
        raise StateError(f"unknown request {kind!r}")  # pragma: no cover

    def _offsets_changed(self, reason: str) -> dict:
        self._settled_cycles = 0
        if self.sm.state is State.TRACKING:
            self.sm.go(State.SLEWING, reason, self.cycle_index)
        return {"cycle": self.cycle_index, "offsets": self.offsets.describe()}

    async def _reset(self) -> dict:
        if self.sm.state is not State.FAULT:
            return {"cycle": self.cycle_index, "message": f"nothing to reset: the state is {self.sm.state.value}"}
        try:
            await self.mount.reset_fault()
        except DeviceFaultError as exc:
            raise StateError(f"the device refused the reset: {exc}") from exc
        except LinkError as exc:
            # The link may have come back after a drop: reconnect once and try again.
            try:
                await self.mount.connect()
                await self.mount.reset_fault()
            except DeviceFaultError as exc2:
                raise StateError(f"the device refused the reset: {exc2}") from exc2
            except LinkError as exc2:
                raise LinkError(f"cannot reset: the link to the mount is down ({exc2})") from exc
        try:
            reading = await self.mount.read_encoders()
        except XymountError as exc:
            raise StateError(f"reset failed: the encoders cannot be read ({exc})") from exc
        if reading.fault != FaultCode.NONE or reading.status & _DRIVE_FAULT_FLAGS:
            raise StateError(f"reset failed: the device still reports {reading.fault.name or _flag_names(reading.status)}")
        self.encoder, self.encoder_mono_s = reading, time.monotonic()
        self.link.ok, self.link.consecutive_bad, self.link.last_good_mono_s = True, 0, self.encoder_mono_s
        self._profile_l.reset(reading.l_deg)
        self._profile_b.reset(reading.b_deg)
        cleared = self.sm.fault_reason
        self.sm.go(State.IDLE, f"reset after fault ({cleared})", self.cycle_index, by_reset=True)
        return {"cycle": self.cycle_index, "message": f"fault cleared: {cleared}"}

    async def _submit(self, kind: str, payload=None) -> dict:
        if not self.running:
            raise StateError("the command cycle is not running")
        future = asyncio.get_running_loop().create_future()
        self._requests.append(_Request(kind, payload, future))
        try:
            return await asyncio.wait_for(future, REQUEST_TIMEOUT_S)
        except asyncio.TimeoutError:
            raise StateError("the command cycle did not take the request in time") from None

    # --- star measurements (between cycles) -----------------------------------------------------
    async def _measure_between_cycles(self, deadline_s: float) -> None:
        """Take the waiting star measurements half-way between two position commands.

        Position commands make a staircase: the axis reaches each setpoint within a fraction of a
        period and holds it until the next command.  Half-way through the hold the axis is still
        and (with the half-cycle lead) on the star's place for that instant, so the encoders read
        before and after the exposure agree and the exposure sees no tracking lag.  Nothing else
        talks to the device meanwhile: this runs in the cycle's own task.

        If the machine holds this task back past the next tick (a reading that comes back that
        late, or a wake-up that late), the axis has stood on a setpoint meant for an earlier
        instant while the star moved on (a 100 ms stall is 1.5" of sidereal motion); after such
        a stall the setpoints take a few cycles to catch the star up (the mount is not on
        target), and the first cycle after missed ticks may send a command worked out before
        them; after a cycle without a fresh reading whether it is on target is not known.  In
        each case the measurement, and those after it, wait for the next cycle.
        """
        period = self.period_s
        # Half-way through the hold, where the setpoints aim; later if the machine ran this cycle
        # late and its command went out too near that moment for the axis to be still by then.
        # Measuring a little later costs nothing: the encoders are read at the exposure and the
        # star's place is computed for that instant, so only the stillness of the axis matters.
        at = max(deadline_s + 0.45 * period, self._command_mono + MIN_SETTLE_PERIODS * period)
        if at > deadline_s + LATEST_MEASURE_PERIODS * period:
            # So late that the next tick is near: measure after the next cycle instead.
            self.metrics.measurements_deferred += 1
            return
        requests, self._measurements = self._measurements, []
        if self._pending is not None and self._pending[0].kind is CommandKind.TRACK:
            # A kept trajectory refers to the last latch, and the measurement latches again.
            self._pending = None
        delay = at - time.monotonic()
        if delay > 0.0:
            await asyncio.sleep(delay)
        for i, request in enumerate(requests):
            try:
                # Held back past the next tick: the setpoint was for an instant long gone.
                result = await self._measure(*request.payload, latest_mono_s=deadline_s + period)
            except _HeldBack as why:
                self.metrics.measurements_deferred += 1
                self._measure_deferred_because = str(why)
                self._measurements = requests[i:] + self._measurements
                return
            except asyncio.CancelledError:
                raise
            except Exception as exc:  # noqa: BLE001 - the caller gets it; the cycle must go on
                if not isinstance(exc, XymountError):
                    log.exception("internal error in a star measurement")
                    exc = StateError(f"internal error in the star measurement: {type(exc).__name__}: {exc}")
                if not request.future.done():
                    request.future.set_exception(exc)
                continue
            if not request.future.done():
                request.future.set_result(result)

    async def _measure(self, target_name: str | None, camera: bool, *, latest_mono_s: float) -> StarMeasurement:
        """Raises _HeldBack when the last cycle was not on the star (see _measure_between_cycles)
        or the first reading is not back by ``latest_mono_s`` (time.monotonic())."""
        target = self.target
        if self.sm.state is not State.TRACKING or not isinstance(target, Sidereal):
            raise StateError(f"a star measurement needs the mount tracking a star on target; the state is "
                             f"{self.sm.state.value}" + (f" ({self.sm.reason})" if self.sm.reason else ""))
        if target_name is not None and target.name != target_name:
            raise StateError(f"the mount is tracking {target.name or 'another star'!r}, not {target_name!r}")
        if self._cycle_after_missed_ticks:
            # The command that cycle sent may have been worked out before the machine stood still
            # (with the one-transaction cycle it always was): the axis holds a place the star left.
            raise _HeldBack("the machine missed ticks before the last cycle")
        if not self._cycle_measured:
            # on_target is judged on real readings only: after an extrapolated one it is not known.
            raise _HeldBack("the last cycle had no fresh reading from the drive")
        if not self.on_target:
            # Catching up (after a cycle the machine held back, say): the setpoint trails the star.
            raise _HeldBack(f"the mount was not on the star (following error {self.following_error_arcsec:.1f}\")")
        if time.monotonic() > latest_mono_s:
            raise _HeldBack("the machine ran the measurement after the next tick was due")
        before = await self.mount.read_encoders()
        if time.monotonic() > latest_mono_s:
            raise _HeldBack("the first reading came back after the next tick was due")
        utc = self.time_source.utc_unix_s(before)
        star_l, star_b = target.true_lb(utc)
        offset = None
        after = before
        if camera:
            if not isinstance(self.mount, StarCamera):
                raise StateError("this mount has no star camera: measure by hand (centre the star and confirm)")
            try:
                offset = await self.mount.camera_offset(star_l, star_b)
            except DeviceFaultError as exc:
                raise StateError(f"the star camera failed: {exc}") from exc
            after = await self.mount.read_encoders()
        return StarMeasurement(target.name, before, after, utc, star_l, star_b, offset)

    async def measure_star(self, *, camera: bool, target_name: str | None = None) -> StarMeasurement:
        """Measure the tracked star between two cycles: encoders, its true place, a camera exposure.

        ``target_name`` (optional) must match the tracked star's name.  Raises StateError unless
        the mount is TRACKING a star; link errors propagate.
        """
        if not self.running:
            raise StateError("the command cycle is not running")
        future = asyncio.get_running_loop().create_future()
        self._measurements.append(_Request("measure", (target_name, camera), future))
        deferred = self.metrics.measurements_deferred
        try:
            return await asyncio.wait_for(future, REQUEST_TIMEOUT_S)
        except asyncio.TimeoutError:
            why = ""
            if self.metrics.measurements_deferred > deferred and self._measure_deferred_because:
                why = f"; it waited for the next cycle, the last time because {self._measure_deferred_because}"
            raise StateError(f"the command cycle did not take the measurement within {REQUEST_TIMEOUT_S:g} s"
                             f"{why}") from None

    # --- the API's entry points -----------------------------------------------------------------
    def _now_utc(self) -> float:
        return self.time_source.utc_unix_s(self.encoder)

    def _check_target(self, target, *, sun_path: bool = True) -> tuple[float, float]:
        """Refuse a target outside the limits now, with the model that is active now, or whose
        slew passes near the Sun."""
        self.sm.require_motion_allowed()
        utc = self._now_utc()
        l_true, b_true = target.true_lb(utc)
        self.limits.check_sky(l_true, b_true)
        model = self.active.model
        try:
            cmd = model.reverse_point(l_true, b_true) if model is not None else (l_true, b_true)
        except ConvergenceError as exc:
            raise LimitError(f"the target is not allowed: the pointing model cannot reach it ({exc})") from exc
        self.limits.check_axes(*cmd)
        if sun_path:
            self._check_sun_path(target, utc, l_true, b_true, self._sun)
        return l_true, b_true

    def _slew_start(self) -> tuple[float, float] | None:
        """Where a new slew starts: the current demand, else the encoders."""
        d = self.demand
        if self.sm.state in (State.SLEWING, State.TRACKING, State.WAITING) and math.isfinite(d.true_l_deg):
            return d.true_l_deg, d.true_b_deg
        if self.encoder is not None:
            return self.encoder.l_deg, self.encoder.b_deg
        return None

    def _check_sun_path(self, target, utc: float, l_true: float, b_true: float, sun: SunGuard) -> None:
        """The straight slew in (L, B) to the target, and the target's own path ahead, keep off the Sun."""
        limits = self.config.limits
        if limits.solar_filter or limits.sun_avoidance_deg <= 0.0:
            return
        if isinstance(target, Body) and target.body == "sun":
            raise LimitError("the Sun cannot be tracked without a solar filter: set limits.solar_filter to true "
                             "once a full-aperture filter is fitted")
        start = self._slew_start()
        if start is not None:
            for f in (i / 48.0 for i in range(49)):
                problem = sun.problem(start[0] + f * wrap180(l_true - start[0]), start[1] + f * (b_true - start[1]), utc)
                if problem:
                    raise LimitError(f"the slew is not allowed: its path passes near the Sun ({problem})")
        if target.moving:
            span, step = (1800.0, 5.0) if isinstance(target, (Satellite, AwaitRise)) else (600.0, 30.0)
            t = utc
            if isinstance(target, AwaitRise):
                t = target.rise_utc_unix_s
            while t <= utc + span:
                p, s = target.true_lb(t)
                if self.limits.sky_violation(p, s) is not None and t > utc:
                    break  # the track ends at the limits before it gets there
                problem = sun.problem(p, s, t)
                if problem:
                    raise LimitError(f"the track is not allowed: in {t - utc:.0f} s the target passes near the Sun "
                                     f"({problem})")
                t += step

    async def _start(self, target, *, sun_path_checked: bool = False) -> dict:
        self._check_target(target, sun_path=not sun_path_checked)
        result = await self._submit("target", target)
        return result | {"target": target.describe()}

    async def slew_lb(self, l_deg: float, b_deg: float) -> dict:
        return await self._start(FixedLB(l_deg, b_deg, self.frame))

    async def slew_azel(self, az_deg: float, el_deg: float) -> dict:
        return await self._start(FixedAzEl(az_deg, el_deg, self.frame))

    def _context(self) -> dict:
        return {"frame": self.frame, "atmosphere": self.atmosphere, "eop": self.eop}

    async def track(self, ra_deg: float, dec_deg: float, *, name: str = "", **motion) -> dict:
        return await self._start(Sidereal(ra_deg, dec_deg, self.config.site, name=name, **motion, **self._context()))

    def satellite(self, line1: str, line2: str, name: str = "") -> Satellite:
        """A satellite target from a TLE, checked (format, checksum, age against the mount's clock)."""
        return Satellite(line1, line2, self.config.site, name=name, now_utc_unix_s=self._now_utc(),
                         max_age_days=self.config.tracking.max_tle_age_days, **self._context())

    async def track_satellite(self, line1: str, line2: str, *, name: str = "") -> dict:
        """Track a satellite now, or wait at its rise point if it rises within the look-ahead."""
        self.sm.require_motion_allowed()
        target = self.satellite(line1, line2, name)
        # Searching for the rise and checking the pass against the Sun take tens of milliseconds:
        # a worker thread (with its own Sun ephemeris), so the cycle keeps its ticks.
        target = await asyncio.to_thread(self._plan_satellite, target, self._now_utc())
        return await self._start(target, sun_path_checked=True)

    def _plan_satellite(self, target: Satellite, utc: float):
        if self.limits.sky_violation(*target.true_lb(utc)) is not None:
            rise = sky.next_allowed(target, self.limits, utc, utc + self.config.tracking.rise_lookahead_s)
            if rise is None:
                raise LimitError(f"{target.name} is outside the limits now and does not come within them in the next "
                                 f"{self.config.tracking.rise_lookahead_s:.0f} s (GET /passes lists its passes)")
            target = AwaitRise(target, rise)
        l_true, b_true = target.true_lb(utc)
        self._check_sun_path(target, utc, l_true, b_true, self.new_sun_guard())
        return target

    async def track_body(self, body: str) -> dict:
        return await self._start(Body(body, self.config.site, **self._context()))

    def park_position(self) -> tuple[float, float]:
        """The park position: the one set at run time (``set_park_position``), else the configured one."""
        return self._park_override if self._park_override is not None else self.config.park_position()

    def describe_park(self) -> dict:
        l_deg, b_deg = self.park_position()
        az, el = self.frame.to_azel(l_deg, b_deg)
        return {"l_deg": l_deg, "b_deg": b_deg, "az_deg": az, "el_deg": el,
                "source": "set" if self._park_override is not None else "configured"}

    async def set_park_position(self, l_deg: float | None = None, b_deg: float | None = None, *,
                                configured: bool = False) -> dict:
        """Make (``l_deg``, ``b_deg``) the park position; without them, where the axes are now
        (refused while the mount moves, or before the first encoder reading); with
        ``configured``, go back to the configured park position."""
        if configured:
            self._park_override = None
            return {"cycle": self.cycle_index, "park": self.describe_park(), "message": "configured park position"}
        if l_deg is None or b_deg is None:
            if self.sm.state not in (State.IDLE, State.PARKED):
                raise StateError(f"the park position can be set to the current position only while the mount is at "
                                 f"rest (IDLE or PARKED); the state is {self.sm.state.value}: stop it first")
            if self.encoder is None:
                raise StateError("the park position cannot be set: the encoders have not been read yet")
            l_deg, b_deg = self.encoder.l_deg, self.encoder.b_deg
        l_deg, b_deg = float(l_deg), float(b_deg)
        if not (math.isfinite(l_deg) and math.isfinite(b_deg)):
            raise InputError("the park position must be finite")
        self.limits.check_axes(l_deg, b_deg, "the park position")
        self._park_override = (l_deg, b_deg)
        return {"cycle": self.cycle_index, "park": self.describe_park(), "message": "park position set"}

    async def park(self) -> dict:
        """Slew to the park position and stop there: state PARKED."""
        l_deg, b_deg = self.park_position()
        if self.sm.state is State.PARKED:
            return {"cycle": self.cycle_index, "message": "already parked"}
        target = ParkPosition(l_deg, b_deg, self.frame)
        self.sm.require_motion_allowed()
        self.limits.check_axes(l_deg, b_deg, "the park position")
        result = await self._submit("target", target)
        return result | {"target": target.describe()}

    async def unpark(self) -> dict:
        return await self._submit("unpark")

    def set_parked_now(self, reason: str = "parked before the service restarted") -> None:
        """Start in PARKED (at start-up, from the store)."""
        if self.running:
            raise StateError("the cycle is running: use park()")
        self.sm.go(State.PARKED, reason, self.cycle_index)

    async def guide(self, direction: str, duration_ms: float, *, rate_arcsec_s: float | None = None) -> dict:
        """A guide pulse: move the target north, south, east or west at the guide rate for ``duration_ms``.

        ``rate_arcsec_s`` (on the sky) replaces the configured guide rate for this pulse (the
        protocols' settable guide rates)."""
        if direction not in DIRECTIONS:
            raise InputError(f"direction must be one of {', '.join(DIRECTIONS)}, not {direction!r}")
        if not (math.isfinite(duration_ms) and 0.0 < duration_ms <= 60000.0):
            raise InputError("duration_ms must be between 0 and 60000")
        rate = self.config.tracking.guide_rate_arcsec_s if rate_arcsec_s is None else float(rate_arcsec_s)
        if not (math.isfinite(rate) and 0.0 < rate <= 3600.0):
            raise InputError(f"the guide rate {rate!r} arcsec/s is outside 0 < rate <= 3600")
        self._require_target("a guide pulse")
        return await self._submit("guide", (direction, duration_ms / 1000.0, rate))

    async def set_sky_offset(self, **values: float) -> dict:
        """Offsets on the sky (dra_arcsec, ddec_arcsec, daz_arcsec, del_arcsec) and drifts
        (ra_rate_arcsec_s, dec_rate_arcsec_s); keys left out keep their values."""
        allowed = {"dra_arcsec", "ddec_arcsec", "daz_arcsec", "del_arcsec", "ra_rate_arcsec_s", "dec_rate_arcsec_s"}
        unknown = set(values) - allowed
        if unknown:
            raise InputError(f"unknown offset(s) {sorted(unknown)}; known: {sorted(allowed)}")
        if not all(math.isfinite(v) for v in values.values()):
            raise InputError("offsets must be finite numbers")
        self._require_target("an offset")
        return await self._submit("sky_offset", values)

    def _require_target(self, what: str) -> None:
        self.sm.require_motion_allowed()
        if self.sm.state not in (State.SLEWING, State.TRACKING, State.WAITING) or self.target is None:
            raise StateError(f"{what} needs a target; the state is {self.sm.state.value}")

    async def move_axis(self, axis: str, rate_deg_s: float) -> dict:
        """Move one axis at a constant rate (0 holds it), the other keeping its motion (ASCOM MoveAxis)."""
        if axis not in ("L", "B"):
            raise InputError(f"axis must be 'L' (primary) or 'B' (secondary), not {axis!r}")
        limit = (self.config.axes.L if axis == "L" else self.config.axes.B).max_rate_deg_s
        if not (math.isfinite(rate_deg_s) and abs(rate_deg_s) <= limit):
            raise LimitError(f"the {axis} rate must be within +-{limit:g} deg/s")
        self.sm.require_motion_allowed()
        utc = self._now_utc()
        current = self.target
        if isinstance(current, AxisMotion):
            l0, b0, rl, rb = current.true_state(utc)
        else:
            start = self._slew_start()
            if start is None:
                raise StateError("the encoders have not been read yet")
            (l0, b0), rl, rb = start, 0.0, 0.0
        rl, rb = (rate_deg_s, rb) if axis == "L" else (rl, rate_deg_s)
        target = AxisMotion(l0, b0, rl, rb, utc, self.config.axes, self.frame)
        result = await self._submit("move_axis", target)
        return result | {"target": target.describe()}

    async def set_environment(self, **weather) -> dict:
        """Weather for refraction from now on: pressure_hpa, temperature_c, relative_humidity."""
        return await self._submit("environment", weather)

    async def set_offset(self, dl_arcsec: float, db_arcsec: float) -> dict:
        if self.sm.state not in (State.SLEWING, State.TRACKING, State.WAITING):
            raise StateError(f"an offset needs a target; the state is {self.sm.state.value}")
        if self.target is not None:
            l_true, b_true = self.target.true_lb(self._now_utc())
            self.limits.check_sky(l_true + dl_arcsec / 3600.0, b_true + db_arcsec / 3600.0, "the offset position")
        return await self._submit("offset", (float(dl_arcsec), float(db_arcsec)))

    async def stop(self, reason: str = "stop requested") -> dict:
        return await self._submit("stop", reason)

    def request_stop_now(self, reason: str) -> None:
        """Ask for a stop at the next cycle boundary without waiting for it (from inside the loop)."""
        self._requests.append(_Request("stop", reason))

    async def reset(self) -> dict:
        return await self._submit("reset")

    async def set_model(self, model, model_id: int | None, name: str | None) -> dict:
        """Swap the pointing model at the next cycle boundary; returns the cycle it took effect."""
        return await self._submit("model", ActiveModel(model, model_id, name))

    def set_model_now(self, model, model_id: int | None, name: str | None) -> None:
        """Install a model before the cycle starts (at start-up)."""
        if self.running:
            raise StateError("the cycle is running: use set_model, which swaps at a cycle boundary")
        self.active = ActiveModel(model, model_id, name)

    # --- status -------------------------------------------------------------------------------
    async def status_async(self) -> dict:
        """:meth:`status`, with the percentiles (about a millisecond of numpy) computed in a worker
        thread, so that a status request never holds the event loop when a tick is due."""
        cached = self._status_cache
        now = time.monotonic()
        if cached is None or now - cached[0] >= STATUS_CACHE_S:
            summary = await asyncio.to_thread(self.metrics.summary, self.rate_hz)
            self._status_cache = (time.monotonic(), summary)
        return self.status()

    def status(self) -> dict:
        now = time.monotonic()
        cached = self._status_cache
        if cached is not None and now - cached[0] < 2.0 * STATUS_CACHE_S:
            cycle = cached[1]
        else:
            cycle = self.metrics.summary(self.rate_hz)
            self._status_cache = (now, cycle)
        return self.snapshot(cycle, now)

    def snapshot(self, cycle: dict, now: float | None = None) -> dict:
        """The status with ``cycle`` as its cycle statistics (the caller decides how fresh)."""
        now = time.monotonic() if now is None else now
        enc = self.encoder
        encoder = None
        if enc is not None:
            az, el = self.frame.to_azel(enc.l_deg, enc.b_deg)
            encoder = {"l_deg": enc.l_deg, "b_deg": enc.b_deg, "az_deg": az, "el_deg": el,
                       "device_time_s": enc.device_time_s, "age_s": now - self.encoder_mono_s,
                       "status": _flag_names(enc.status), "fault": enc.fault.name}
        target = None
        if self.target is not None:
            target = self.target.describe()
            d = self.demand
            if math.isfinite(d.true_l_deg):
                target |= {"true_l_deg": d.true_l_deg, "true_b_deg": d.true_b_deg,
                           "command_l_deg": d.command_l_deg, "command_b_deg": d.command_b_deg,
                           "setpoint_l_deg": d.setpoint_l_deg, "setpoint_b_deg": d.setpoint_b_deg}
        history = self.sm.history[-1] if self.sm.history else None
        return {
            "state": self.sm.state.value,
            "reason": self.sm.reason,
            "fault": self.sm.fault_reason,
            "since_cycle": history.cycle if history else None,
            "since_unix_s": history.time_unix_s if history else None,
            "encoder": encoder,
            "target": target,
            "on_target": self.on_target,
            "following_error_arcsec": (self.following_error_arcsec
                                       if self.target is not None and math.isfinite(self.following_error_arcsec) else None),
            "target_error_arcsec": (self.target_error_arcsec
                                    if self.target is not None and math.isfinite(self.target_error_arcsec) else None),
            "offset": self.offsets.describe(),
            "model": self.active.describe(),
            "cycle": cycle | {"index": self.cycle_index, "tick": self.tick_index, "running": self.running},
            "link": {"ok": self.link.ok, "errors": self.link.errors, "last_error": self.link.last_error,
                     "one_transaction": self.one_transaction,
                     "consecutive_bad_cycles": self.link.consecutive_bad,
                     "last_good_cycle": self.link.last_good_cycle},
            "time_source": self.time_source.name,
            "park": self.describe_park(),
        } | self._sky_status(target)

    def _sky_status(self, target: dict | None) -> dict:
        """The issue-13 read-back: places on the sky, sidereal time, site, time, Earth orientation.

        Computed at most every STATUS_CACHE_S (a monitor may poll many times a cycle); the
        encoder, target and demand fields of the status itself are always fresh.
        """
        now = time.monotonic()
        cached = self._sky_cache
        key = (id(self.target), self.atmosphere.version, self.sm.state)
        if cached is not None and now - cached[0] < STATUS_CACHE_S and cached[1] == key:
            if target is not None:
                target |= cached[3]
            return cached[2]
        extra: dict = {}
        out = self._sky_status_now(extra if target is not None else None)
        if target is not None:
            target |= extra
        self._sky_cache = (now, key, out, extra)
        return out

    def _sky_status_now(self, target: dict | None) -> dict:
        utc = self._now_utc()
        site = self.config.site
        if self._readback is None:
            self._readback = sky.SkyReadback(site, self.atmosphere, self.eop)
        rb = self._readback
        out = {
            "mount_kind": self.config.mount,
            "site": {"lat_deg": site.latitude_deg, "lon_deg": site.longitude_deg, "height_m": site.height_m},
            "time": {"utc": sky.iso_utc(utc), "source": self.time_source.name,
                     "speed": getattr(self.time_source, "speed", 1.0)},
            "lst_deg": rb.lst_deg(utc),
            "earth_orientation": self.eop.describe(utc),
            "environment": self.atmosphere.describe(),
            "mount": None,
        }
        try:
            if target is not None and math.isfinite(self.demand.true_l_deg):
                az, el = self.frame.to_azel(self.demand.true_l_deg, self.demand.true_b_deg)
                target |= {"az_deg": az, "el_deg": el, "rate_l_deg_s": self.demand.rate_l_deg_s,
                           "rate_b_deg_s": self.demand.rate_b_deg_s} | rb.of(az, el, utc)
            enc = self.encoder
            if enc is not None:
                model = self.active.model
                l_true, b_true = model.apply_point(enc.l_deg, enc.b_deg) if model is not None else (enc.l_deg, enc.b_deg)
                az, el = self.frame.to_azel(l_true, b_true)
                out["mount"] = {"l_deg": l_true, "b_deg": b_true, "az_deg": az, "el_deg": el} | rb.of(az, el, utc)
        except (XymountError, ValueError, ArithmeticError) as exc:  # a read-back must never break /status
            out["sky_error"] = str(exc)
        if self.eop.describe(utc).get("warning"):
            out.setdefault("warnings", []).append(self.eop.describe(utc)["warning"])
        return out


@functools.lru_cache(maxsize=512)
def _flag_names(status: StatusFlag) -> str:
    names = [flag.name for flag in StatusFlag if flag and flag in status]
    return "|".join(names) if names else "NONE"


def _limit_words(target, problem: str) -> str:
    if isinstance(target, (Satellite, AwaitRise)):
        return f"the pass of {target.name} left the limits: {problem}"
    return f"the target reached a limit: {problem}"


def _target_words(target) -> str:
    if isinstance(target, (Satellite, AwaitRise)):
        return f"satellite {target.name}"
    if isinstance(target, Body):
        return f"the {target.name}" if target.body in ("sun", "moon") else target.name
    if isinstance(target, AxisMotion):
        return f"axis rates L {target.rl:.4f}, B {target.rb:.4f} deg/s"
    if isinstance(target, Sidereal):
        label = f" ({target.name})" if target.name else ""
        return f"RA {target.ra_deg:.5f}, Dec {target.dec_deg:.5f} deg{label}"
    if isinstance(target, FixedAzEl):
        return f"az {target.az_deg:.5f}, el {target.el_deg:.5f} deg"
    return f"L {target.l_deg:.5f}, B {target.b_deg:.5f} deg"
