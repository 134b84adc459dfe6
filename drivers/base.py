"""The one asynchronous ``Mount`` protocol that the control service talks to.

Real hardware (Modbus TCP/RTU drives, an ASCII serial controller) and the simulated mount sit
behind it the same way, in the spirit of ophyd-async: the caller never knows which backend it
has.  Values carry their units in their names; angles are degrees, rates degrees per second.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable


class Axis(enum.IntEnum):
    """The two axes of an X-Y mount: L is the primary (horizontal, north-south), B the secondary."""

    L = 0
    B = 1


class StatusFlag(enum.IntFlag):
    """Bits of the device status word (the same bits in every protocol)."""

    NONE = 0
    READY = 1 << 0  # drive powered and enabled
    MOVING_L = 1 << 1
    MOVING_B = 1 << 2
    IN_POSITION = 1 << 3  # both axes within the position window of their command
    FAULT = 1 << 4  # a fault is latched; see the fault code
    WATCHDOG_STOP = 1 << 5  # the axes were stopped because the controller went silent
    ENCODER_STALE = 1 << 6  # an encoder stopped updating
    LIMIT_L = 1 << 7
    LIMIT_B = 1 << 8


class FaultCode(enum.IntEnum):
    """Fault codes reported by the device (0 = no fault)."""

    NONE = 0
    DRIVE_FAULT = 1
    ENCODER_STUCK = 2
    WATCHDOG = 3
    LIMIT = 4
    OVERCURRENT = 5


@dataclass(frozen=True, slots=True)
class EncoderReading:
    """Both encoders, read in one transaction, with the device's own timestamp."""

    l_deg: float
    b_deg: float
    device_time_s: float  # the device's clock at the moment it latched the encoders
    status: StatusFlag
    fault: FaultCode = FaultCode.NONE


@dataclass(frozen=True, slots=True)
class DeviceInfo:
    vendor: str
    model: str
    firmware: str
    counts_per_rev_l: int
    counts_per_rev_b: int
    protocol_version: int = 1


@dataclass(frozen=True, slots=True)
class DeviceStatus:
    status: StatusFlag
    fault: FaultCode
    device_time_s: float
    heartbeat_timeout_s: float
    extra: dict = field(default_factory=dict)


@runtime_checkable
class Mount(Protocol):
    """What the control service needs from a mount, whatever the link."""

    async def connect(self) -> None:
        """Open the link; raises LinkDownError if the device does not answer."""

    async def close(self) -> None:
        """Close the link; safe to call twice."""

    async def read_encoders(self) -> EncoderReading:
        """Both encoder angles, latched together by the device."""

    async def command_position(self, l_deg: float, b_deg: float) -> None:
        """Servo both axes to these encoder angles (within the device's rate limits)."""

    async def command_rate(self, l_deg_s: float, b_deg_s: float) -> None:
        """Drive both axes at these rates."""

    async def command_track(self, l_deg: float, b_deg: float, l_deg_s: float, b_deg_s: float) -> None:
        """Follow a trajectory: be at (l, b) at the device time of the latest encoder reading, moving
        at (l_deg_s, b_deg_s) (a position setpoint with its velocity, so that a fast target is
        followed without the lag of a staircase of position commands)."""

    async def stop(self) -> None:
        """Decelerate both axes to rest."""

    async def read_status(self) -> DeviceStatus:
        """The status word, the latched fault and the device clock."""

    async def reset_fault(self) -> None:
        """Clear a latched fault (the device refuses if the cause is still present)."""

    async def heartbeat(self) -> None:
        """Tell the device's watchdog the controller is alive."""

    async def info(self) -> DeviceInfo:
        """Vendor, model and encoder scales from the device's information registers."""


#: Capability bits of the device information (the same bits in both wire protocols).
CAPABILITY_CAMERA = 1 << 0  # the device carries a star camera
CAPABILITY_EXCHANGE = 1 << 1  # one transaction per cycle: Modbus function 23, the CYC line


class CommandKind(enum.IntEnum):
    """What a cycle transaction commands (the values are the Modbus command codes)."""

    NONE = 0  # no motion command: the transaction only feeds the watchdog and reads the encoders
    POSITION = 2  # servo to (l_deg, b_deg)
    TRACK = 5  # be at (l_deg, b_deg) at the latest encoder latch, moving at (l_deg_s, b_deg_s)


@dataclass(frozen=True, slots=True)
class CycleCommand:
    """The motion command that rides in one cycle transaction (see :class:`CycleExchange`)."""

    kind: CommandKind
    l_deg: float = 0.0
    b_deg: float = 0.0
    l_deg_s: float = 0.0
    b_deg_s: float = 0.0


@runtime_checkable
class CycleExchange(Protocol):
    """A mount that does a whole command cycle in one transaction.

    ``exchange`` writes the command (or, with None, only feeds the watchdog), then latches and
    reads both encoders, in one request and one reply: Modbus "read/write multiple registers"
    (function 23, whose write is done before its read), or the ``CYC`` line of the ASCII
    protocol.  A ``TRACK`` command refers to the latch *before* this transaction's own, i.e. the
    reading the command was computed from.  ``supports_exchange`` is true once connected to a
    device that offers it (capability bit ``CAPABILITY_EXCHANGE``) unless switched off.
    """

    supports_exchange: bool

    async def exchange(self, command: CycleCommand | None) -> EncoderReading:
        """Send ``command`` with the heartbeat, and return the encoders latched after it."""


class CameraStatus(enum.IntEnum):
    """State of the star camera's latest measurement."""

    NONE = 0  # no exposure taken yet
    OK = 1  # the star was found; the offset is valid
    OUT_OF_FIELD = 2  # the star is outside the camera's field of view
    UNAVAILABLE = 3  # the device has no camera, or it failed


@dataclass(frozen=True, slots=True)
class CameraOffset:
    """Offset of a star from the real optical axis, as the mount's star camera measures it.

    ``dx_arcsec`` is along increasing L (an on-sky angle, i.e. dL cos B), ``dy_arcsec`` along
    increasing B; both are NaN unless ``status`` is OK.  ``l_deg``, ``b_deg`` and
    ``device_time_s`` are the encoders and the device clock latched at the exposure, so a
    measurement taken while the mount tracks refers to exactly where it was.
    """

    dx_arcsec: float
    dy_arcsec: float
    status: CameraStatus
    sequence: int  # increments with every exposure, so a stale result can be recognised
    # Where the mount was at the exposure, as the device latched it (NaN if not reported):
    l_deg: float = math.nan
    b_deg: float = math.nan
    device_time_s: float = math.nan

    @property
    def in_field(self) -> bool:
        return self.status == CameraStatus.OK


@runtime_checkable
class StarCamera(Protocol):
    """A mount whose device also carries a star camera (the simulator does, over both protocols)."""

    async def camera_offset(self, star_l_deg: float, star_b_deg: float) -> CameraOffset:
        """Expose on a star whose true position is (L, B) and return its offset from the axis."""
