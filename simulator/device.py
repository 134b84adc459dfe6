"""The simulated mount device: state, axis dynamics, watchdog, star camera, faults.

This is the protocol-independent core.  The Modbus and ASCII servers are thin shells that
decode a request, call one method here and encode the answer; they never touch the state.
Time comes from a :class:`~simulator.clock.SimClock`: every request first brings the device
up to the clock's ``now`` (:meth:`MountDevice.update`), integrating the servo in fixed steps
of a millisecond, so the same code runs faster than real time or stepped by hand in tests.

Each axis is a servo with rate and acceleration limits that follows a position command
(trapezoidal profile: it brakes in time to stop on the target) or a rate command; the encoder
reads the axis angle quantised to whole counts.  Where the optical axis really points follows
from the encoder angles through :mod:`simulator.physics` (the truth the pointing model is
checked against), and the star camera measures a star's offset from that real axis.

The watchdog is armed by the first command or heartbeat (a write; reads do not count, so a
monitoring tool cannot keep a runaway mount alive); if no further one arrives within the
timeout (device time), the axes are braked to rest and WATCHDOG_STOP is latched until a fault
reset.
"""

from __future__ import annotations

import collections
import enum
import math
from dataclasses import dataclass

import numpy as np

from drivers.base import CAPABILITY_CAMERA, CAPABILITY_EXCHANGE, CameraStatus, DeviceInfo, FaultCode, StatusFlag
from drivers.codec_common import (CameraBlock, EncoderBlock, arcsec_to_mas, counts_to_deg, deg_to_counts,
                                  wrap_l_deg)
from service.errors import DeviceFaultError, LimitError
from simulator import physics
from simulator.clock import SimClock
from simulator.config import AxisConfig, SimulatorConfig
from simulator.faults import Faults

STEP_S = 1e-3  # the servo's update period (device time advances in whole steps)


def _ticks_at(t_s: float) -> int:
    return math.floor(t_s / STEP_S + 1e-6)  # the tolerance absorbs float error in 0.1 / 0.001


class AxisMode(enum.Enum):
    HOLD = "hold"  # at rest (or braking to rest)
    POSITION = "position"
    RATE = "rate"
    TRACK = "track"  # follow target_deg moving at target_rate_deg_s (position with velocity feed-forward)


@dataclass
class AxisState:
    """One axis: true angle (what a perfect encoder would read), velocity and servo mode."""

    config: AxisConfig
    position_deg: float
    velocity_deg_s: float = 0.0
    mode: AxisMode = AxisMode.HOLD
    target_deg: float = 0.0
    target_rate_deg_s: float = 0.0

    def step(self, dt_s: float) -> None:
        cfg = self.config
        a_max = cfg.max_accel_deg_s2
        if self.mode is AxisMode.POSITION:
            error = self.target_deg - self.position_deg
            # The highest speed from which braking at a_max, one step of a_max*dt at a time,
            # still stops on the target (the discrete form of sqrt(2 a |error|): no overshoot).
            step_dv = a_max * dt_s
            v_brake = step_dv * (math.sqrt(0.25 + 2.0 * abs(error) / (step_dv * dt_s)) - 0.5)
            v_want = math.copysign(min(cfg.max_rate_deg_s, v_brake), error)
        elif self.mode is AxisMode.RATE:
            v_want = max(-cfg.max_rate_deg_s, min(cfg.max_rate_deg_s, self.target_rate_deg_s))
        elif self.mode is AxisMode.TRACK:
            # The trajectory moves on; the servo feeds its velocity forward and closes the gap at
            # the speed from which it can still brake onto the moving target.
            self.target_deg += self.target_rate_deg_s * dt_s
            # The gap left at the end of this step if the axis coasts at its present speed.
            error = self.target_deg - (self.position_deg + self.velocity_deg_s * dt_s)
            step_dv = a_max * dt_s
            v_brake = step_dv * (math.sqrt(0.25 + 2.0 * abs(error) / (step_dv * dt_s)) - 0.5)
            v_want = self.target_rate_deg_s + math.copysign(min(cfg.max_rate_deg_s, v_brake), error)
            v_want = max(-cfg.max_rate_deg_s, min(cfg.max_rate_deg_s, v_want))
        else:
            v_want = 0.0
        dv_max = a_max * dt_s
        self.velocity_deg_s += max(-dv_max, min(dv_max, v_want - self.velocity_deg_s))
        new_position = self.position_deg + self.velocity_deg_s * dt_s
        if self.mode is AxisMode.TRACK:
            after = self.target_deg - new_position
            if abs(after) <= dv_max * dt_s and abs(self.velocity_deg_s - self.target_rate_deg_s) <= 2.0 * dv_max:
                new_position, self.velocity_deg_s = self.target_deg, self.target_rate_deg_s
        if self.mode is AxisMode.POSITION:
            # Arrive: the step reaches (or crosses) the target at a speed the servo kills in a step.
            before, after = self.target_deg - self.position_deg, self.target_deg - new_position
            crossing = before == 0.0 or before * after <= 0.0
            settling = abs(after) <= dv_max * dt_s  # closer than one braking step can resolve
            if (crossing or settling) and abs(self.velocity_deg_s) <= 2.0 * dv_max:
                new_position, self.velocity_deg_s = self.target_deg, 0.0
        if new_position < cfg.min_deg or new_position > cfg.max_deg:
            new_position = min(cfg.max_deg, max(cfg.min_deg, new_position))
            self.velocity_deg_s = 0.0
            self.mode = AxisMode.HOLD
        self.position_deg = new_position

    @property
    def at_limit(self) -> bool:
        return not self.config.min_deg < self.position_deg < self.config.max_deg

    @property
    def moving(self) -> bool:
        return self.velocity_deg_s != 0.0

    @property
    def idle(self) -> bool:
        """At rest and nothing will move it (integration can be skipped)."""
        if self.velocity_deg_s != 0.0:
            return False
        if self.mode is AxisMode.HOLD:
            return True
        if self.mode is AxisMode.POSITION:
            return self.position_deg == self.target_deg
        return self.target_rate_deg_s == 0.0 and (self.mode is AxisMode.RATE or self.position_deg == self.target_deg)

    def in_position(self) -> bool:
        if self.moving:
            return False
        if self.mode is AxisMode.POSITION:
            return abs(self.target_deg - self.position_deg) * 3600.0 <= self.config.position_window_arcsec
        return self.mode is AxisMode.HOLD


@dataclass(frozen=True, slots=True)
class CameraResult:
    """A star camera measurement: the star minus the real optical axis, in arcsec on the sky."""

    dx_arcsec: float  # along increasing L, times cos B
    dy_arcsec: float  # along increasing B
    status: CameraStatus
    sequence: int
    # The encoders and the device clock latched at the exposure (wire units):
    l_counts: int = 0
    b_counts: int = 0
    device_time_us: int = 0

    def block(self) -> CameraBlock:
        """The result in wire units, as both protocols carry it."""
        ok = self.in_field
        return CameraBlock(arcsec_to_mas(self.dx_arcsec) if ok else 0, arcsec_to_mas(self.dy_arcsec) if ok else 0,
                           self.status, self.sequence, self.l_counts, self.b_counts, self.device_time_us)

    @property
    def in_field(self) -> bool:
        return self.status == CameraStatus.OK


class MountDevice:
    """A simulated X-Y mount and its drive electronics."""

    def __init__(self, config: SimulatorConfig | None = None, clock: SimClock | None = None) -> None:
        self.config = config or SimulatorConfig()
        self.clock = clock or SimClock()
        self.errors = self.config.errors
        self.faults = Faults(**self.config.faults)
        self.info = DeviceInfo(vendor=self.config.vendor, model=self.config.model,
                               firmware=self.config.firmware,
                               counts_per_rev_l=self.config.axis_l.counts_per_rev,
                               counts_per_rev_b=self.config.axis_b.counts_per_rev)
        self.capabilities = ((CAPABILITY_CAMERA if self.config.camera.available else 0)
                             | (CAPABILITY_EXCHANGE if self.config.cycle_transaction else 0))
        self.axis_l = AxisState(self.config.axis_l, self.config.start_l_deg)
        self.axis_b = AxisState(self.config.axis_b, self.config.start_b_deg)
        self._ticks = _ticks_at(self.clock.now_s())
        self.watchdog_timeout_s = self.config.watchdog_timeout_s
        self.watchdog_armed = False
        self.last_contact_s = self.time_s
        self.fault = FaultCode.NONE
        self.watchdog_stopped = False
        self._frozen_counts: tuple[int | None, int | None] = (None, None)
        self._rng = np.random.default_rng(self.config.seed)
        self._link_rng = np.random.default_rng(self.config.seed + 1)
        self.camera_sequence = 0
        self.last_camera: CameraResult = CameraResult(math.nan, math.nan, CameraStatus.NONE, 0)
        self.requests_served = 0
        #: Requests received, by Modbus function ("fc3", "fc23", ...) or line verb ("ENC", "CYC", ...).
        self.transactions: collections.Counter[str] = collections.Counter()
        self.latched_at_s = self.time_s  # device time of the latest encoder latch (MOVE_TRACK refers to it)
        self.faults.subscribe(self._on_fault_change)
        self._on_fault_change("stuck_encoder", self.faults.stuck_encoder)
        self._on_fault_change("drive_fault", self.faults.drive_fault)

    # --- time -------------------------------------------------------------------------------
    def update(self) -> None:
        """Bring the device up to the clock's current time."""
        self.advance_to(self.clock.now_s())

    @property
    def time_s(self) -> float:
        """Device time: the servo runs in whole steps of STEP_S, so this is a multiple of it."""
        return self._ticks * STEP_S

    def advance_to(self, t_s: float) -> None:
        target = _ticks_at(t_s)
        while self._ticks < target:
            deadline = self._watchdog_deadline()
            deadline_tick = math.ceil(deadline / STEP_S - 1e-6) if deadline is not None else None
            stop_at = min(target, deadline_tick) if deadline_tick is not None else target
            self._integrate(max(0, stop_at - self._ticks))
            self._ticks = max(self._ticks, stop_at)
            if deadline_tick is not None and self._ticks >= deadline_tick:
                self._trip_watchdog()

    def step(self, dt_s: float) -> None:
        """Advance the device by ``dt_s`` seconds of device time (independent of the clock)."""
        self.advance_to(self.time_s + dt_s)

    def _integrate(self, n_steps: int) -> None:
        # Fixed steps: the servo's braking profile is exact only for a constant step.
        for _ in range(n_steps):
            if self.axis_l.idle and self.axis_b.idle:
                return  # at rest nothing changes; skip the remaining steps
            self.axis_l.step(STEP_S)
            self.axis_b.step(STEP_S)

    def _watchdog_deadline(self) -> float | None:
        if not self.watchdog_armed or self.watchdog_stopped or self.watchdog_timeout_s <= 0:
            return None
        return self.last_contact_s + self.watchdog_timeout_s

    def _trip_watchdog(self) -> None:
        self.watchdog_stopped = True
        self._latch(FaultCode.WATCHDOG)
        self._brake()

    # --- faults -----------------------------------------------------------------------------
    def _on_fault_change(self, name: str, value) -> None:
        if name == "stuck_encoder":
            if value is None:
                self._frozen_counts = (None, None)
            else:
                l_counts, b_counts = self._live_counts()
                self._frozen_counts = (l_counts if value in ("L", "both") else None,
                                       b_counts if value in ("B", "both") else None)
                self._latch(FaultCode.ENCODER_STUCK)
                self._brake()
        elif name == "drive_fault" and value:
            self._latch(FaultCode.DRIVE_FAULT)
            self._brake()

    def _latch(self, code: FaultCode) -> None:
        if self.fault == FaultCode.NONE:
            self.fault = code

    def _brake(self) -> None:
        for axis in (self.axis_l, self.axis_b):
            axis.mode = AxisMode.HOLD

    def _cause_present(self) -> FaultCode:
        if self.faults.drive_fault:
            return FaultCode.DRIVE_FAULT
        if self.faults.stuck_encoder is not None:
            return FaultCode.ENCODER_STUCK
        return FaultCode.NONE

    def _contact(self) -> None:
        """A command or heartbeat from the controller: feeds (and arms) the watchdog."""
        self.update()
        self.last_contact_s = self.time_s
        self.watchdog_armed = True
        self.requests_served += 1

    def _refuse_if_faulted(self, what: str) -> None:
        if self.fault != FaultCode.NONE:
            raise DeviceFaultError(f"{what} refused: fault {self.fault.name} is latched", code=int(self.fault))

    # --- controller API (what the protocol servers call) -------------------------------------
    def heartbeat(self) -> None:
        self._contact()

    def set_watchdog_timeout_s(self, timeout_s: float) -> None:
        if not 0.0 <= timeout_s <= 65.535:
            raise LimitError(f"watchdog timeout must be within [0, 65.535] s, got {timeout_s}")
        self._contact()
        self.watchdog_timeout_s = timeout_s

    def command_position(self, l_deg: float, b_deg: float) -> None:
        """Servo both axes to these encoder angles (degrees)."""
        self._contact()
        self._check_travel(l_deg, b_deg)
        self._refuse_if_faulted("position command")
        for axis, target in ((self.axis_l, l_deg), (self.axis_b, b_deg)):
            axis.mode, axis.target_deg = AxisMode.POSITION, float(target)

    def command_position_counts(self, l_counts: int, b_counts: int) -> None:
        self.command_position(counts_to_deg(l_counts, self.info.counts_per_rev_l),
                              counts_to_deg(b_counts, self.info.counts_per_rev_b))

    def command_track(self, l_deg: float, b_deg: float, l_deg_s: float, b_deg_s: float) -> None:
        """Follow a trajectory: at the device time of the latest encoder latch the axes should be
        at (l, b), moving at (l_deg_s, b_deg_s) (MOVE_TRACK / TRK)."""
        self._contact()
        for axis, rate, name in ((self.axis_l, l_deg_s, "L"), (self.axis_b, b_deg_s, "B")):
            if not math.isfinite(rate) or abs(rate) > axis.config.max_rate_deg_s:
                raise LimitError(f"{name} rate {rate} deg/s exceeds the limit of {axis.config.max_rate_deg_s} deg/s")
        since = self.time_s - self.latched_at_s
        now_l, now_b = l_deg + l_deg_s * since, b_deg + b_deg_s * since
        self._check_travel(now_l, now_b)
        self._refuse_if_faulted("trajectory command")
        for axis, target, rate in ((self.axis_l, now_l, l_deg_s), (self.axis_b, now_b, b_deg_s)):
            axis.mode, axis.target_deg, axis.target_rate_deg_s = AxisMode.TRACK, float(target), float(rate)

    def command_track_counts(self, l_counts: int, b_counts: int, l_deg_s: float, b_deg_s: float) -> None:
        self.command_track(counts_to_deg(l_counts, self.info.counts_per_rev_l),
                           counts_to_deg(b_counts, self.info.counts_per_rev_b), l_deg_s, b_deg_s)

    def command_rate(self, l_deg_s: float, b_deg_s: float) -> None:
        """Drive both axes at these rates (degrees per second), within the rate limits."""
        self._contact()
        for axis, rate, name in ((self.axis_l, l_deg_s, "L"), (self.axis_b, b_deg_s, "B")):
            if not math.isfinite(rate) or abs(rate) > axis.config.max_rate_deg_s:
                raise LimitError(f"{name} rate {rate} deg/s exceeds the limit of {axis.config.max_rate_deg_s} deg/s")
        self._refuse_if_faulted("rate command")
        for axis, rate in ((self.axis_l, l_deg_s), (self.axis_b, b_deg_s)):
            axis.mode, axis.target_rate_deg_s = AxisMode.RATE, float(rate)

    def stop(self) -> None:
        """Brake both axes to rest; always accepted, even with a fault latched."""
        self._contact()
        self._brake()

    def reset_fault(self) -> None:
        """Clear the latched fault; refused while its cause is still present."""
        self._contact()
        cause = self._cause_present()
        if cause != FaultCode.NONE:
            raise DeviceFaultError(f"fault reset refused: the cause of {cause.name} is still present",
                                   code=int(cause))
        self.fault = FaultCode.NONE
        self.watchdog_stopped = False

    def _check_travel(self, l_deg: float, b_deg: float) -> None:
        for axis, value, name in ((self.axis_l, l_deg, "L"), (self.axis_b, b_deg, "B")):
            cfg = axis.config
            if not math.isfinite(value) or not cfg.min_deg <= value <= cfg.max_deg:
                raise LimitError(f"{name} = {value} deg is outside the axis travel "
                                 f"[{cfg.min_deg}, {cfg.max_deg}] deg")

    # --- readings ---------------------------------------------------------------------------
    def _live_counts(self) -> tuple[int, int]:
        l_counts = deg_to_counts(wrap_l_deg(self.axis_l.position_deg), self.info.counts_per_rev_l)
        if l_counts >= self.info.counts_per_rev_l // 2:
            l_counts -= self.info.counts_per_rev_l
        return l_counts, deg_to_counts(self.axis_b.position_deg, self.info.counts_per_rev_b)

    def status_word(self) -> StatusFlag:
        flags = StatusFlag.NONE
        if not self.faults.drive_fault:
            flags |= StatusFlag.READY
        if self.axis_l.moving:
            flags |= StatusFlag.MOVING_L
        if self.axis_b.moving:
            flags |= StatusFlag.MOVING_B
        if self.axis_l.in_position() and self.axis_b.in_position():
            flags |= StatusFlag.IN_POSITION
        if self.fault != FaultCode.NONE:
            flags |= StatusFlag.FAULT
        if self.watchdog_stopped:
            flags |= StatusFlag.WATCHDOG_STOP
        if self.faults.stuck_encoder is not None:
            flags |= StatusFlag.ENCODER_STALE
        if self.axis_l.at_limit:
            flags |= StatusFlag.LIMIT_L
        if self.axis_b.at_limit:
            flags |= StatusFlag.LIMIT_B
        return flags

    def encoder_block(self) -> EncoderBlock:
        """Latch both encoders, the clock and the status together (one consistent record)."""
        self.update()
        self.latched_at_s = self.time_s
        l_counts, b_counts = self._live_counts()
        frozen_l, frozen_b = self._frozen_counts
        return EncoderBlock(l_counts=frozen_l if frozen_l is not None else l_counts,
                            b_counts=frozen_b if frozen_b is not None else b_counts,
                            device_time_us=max(0, round(self.time_s * 1e6)),
                            status=self.status_word(), fault=self.fault,
                            watchdog_timeout_ms=round(self.watchdog_timeout_s * 1000))

    def encoder_deg(self) -> tuple[float, float]:
        """The quantised encoder angles in degrees, as a driver would read them."""
        block = self.encoder_block()
        return (counts_to_deg(block.l_counts, self.info.counts_per_rev_l),
                counts_to_deg(block.b_counts, self.info.counts_per_rev_b))

    def true_pointing(self) -> tuple[float, float]:
        """Where the real optical axis points now (L, B in degrees), from physics.py."""
        self.update()
        l_true, b_true = physics.true_pointing(self.axis_l.position_deg, self.axis_b.position_deg, self.errors)
        return float(l_true), float(b_true)

    # --- star camera ------------------------------------------------------------------------
    def camera_offset(self, star_l_deg: float, star_b_deg: float) -> CameraResult:
        """Expose on a star at true (L, B): its offset from the real optical axis, in arcsec.

        ``dx`` is along L times cos B and ``dy`` along B (physics.sky_offset_arcsec at the
        axis angles), plus seeded Gaussian noise; a star beyond the field radius is reported
        OUT_OF_FIELD with NaN offsets.
        """
        latch = self.encoder_block()  # brings the device up to now, and says where it is
        self.camera_sequence = (self.camera_sequence + 1) & 0xFFFF
        at = {"l_counts": latch.l_counts, "b_counts": latch.b_counts, "device_time_us": latch.device_time_us}
        cam = self.config.camera
        if not cam.available:
            result = CameraResult(math.nan, math.nan, CameraStatus.UNAVAILABLE, self.camera_sequence, **at)
        else:
            l_ax, b_ax = self.axis_l.position_deg, self.axis_b.position_deg
            axis_vec = physics.optical_axis(l_ax, b_ax, self.errors)
            star_vec = physics.lb_to_vector(star_l_deg, star_b_deg)
            if float(np.dot(axis_vec, star_vec)) <= 0.0:
                dx = dy = math.inf
            else:
                dx, dy = (float(v) for v in physics.sky_offset_arcsec(axis_vec, star_vec, l_ax, b_ax))
            if math.hypot(dx, dy) > cam.fov_radius_arcsec:
                result = CameraResult(math.nan, math.nan, CameraStatus.OUT_OF_FIELD, self.camera_sequence, **at)
            else:
                noise_x, noise_y = self._rng.normal(0.0, cam.noise_arcsec, 2) if cam.noise_arcsec else (0.0, 0.0)
                result = CameraResult(dx + float(noise_x), dy + float(noise_y), CameraStatus.OK,
                                      self.camera_sequence, **at)
        self.last_camera = result
        return result

    # --- link faults (used by the servers) ----------------------------------------------------
    def corrupt_this_reply(self) -> bool:
        """Draw (seeded) whether the next reply is garbled."""
        p = self.faults.corrupt_probability
        return p > 0.0 and (p >= 1.0 or float(self._link_rng.random()) < p)
