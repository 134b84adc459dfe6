"""Units, scaling and integrity checks shared by both wire protocols (pure, no I/O).

Both the Modbus register map and the ASCII line protocol carry the same integers: encoder
positions in **counts** of the device's encoder (``counts_per_rev`` per turn, from the device
information), rates in **micro-degrees per second**, star coordinates for the camera in
**micro-degrees**, camera offsets in **milli-arcseconds** and device time in **microseconds**.
This module converts between those integers and the floating-point degrees the rest of
xymount uses, and holds the CRC-16 both protocols use to protect their payloads.

Every conversion checks its range and raises instead of wrapping silently: a value that does
not fit its field is a caller's mistake (:class:`~service.errors.InputError`) on the way out
and a garbled frame (:class:`~service.errors.BadFrameError`) on the way in.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from drivers.base import CameraOffset, CameraStatus, EncoderReading, FaultCode, StatusFlag

from service.errors import BadFrameError, DeviceFaultError, InputError

INT32_MIN = -(1 << 31)
INT32_MAX = (1 << 31) - 1
UINT16_MAX = 0xFFFF

#: Default encoder resolution of the simulated mount: 2**26 counts per turn (0.0193" per count).
DEFAULT_COUNTS_PER_REV = 1 << 26

MICRODEG_PER_DEG = 1_000_000
MAS_PER_ARCSEC = 1000
US_PER_S = 1_000_000


def _crc_table() -> tuple[int, ...]:
    table = []
    for byte in range(256):
        crc = byte
        for _ in range(8):
            crc = (crc >> 1) ^ 0xA001 if crc & 1 else crc >> 1
        table.append(crc)
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_modbus(data: bytes) -> int:
    """CRC-16/MODBUS (poly 0xA001 reflected, init 0xFFFF) of ``data``; ``b"123456789"`` -> 0x4B37."""
    crc = 0xFFFF
    table = _CRC_TABLE
    for byte in data:
        crc = (crc >> 8) ^ table[(crc ^ byte) & 0xFF]
    return crc


def registers_to_bytes(registers) -> bytes:
    """Registers as the big-endian byte string they travel as (high byte first)."""
    return struct.pack(f">{len(registers)}H", *registers)


def check_int32(value: int, what: str) -> int:
    if not INT32_MIN <= value <= INT32_MAX:
        raise InputError(f"{what} = {value} does not fit a signed 32-bit field")
    return value


def wrap_l_deg(l_deg: float) -> float:
    """L folded into [-180, 180) degrees."""
    return (float(l_deg) + 180.0) % 360.0 - 180.0


def deg_to_counts(angle_deg: float, counts_per_rev: int, what: str = "angle") -> int:
    """Nearest encoder count for an angle in degrees (no wrapping: the caller folds L first)."""
    if not math.isfinite(angle_deg):
        raise InputError(f"{what} must be a finite number of degrees, got {angle_deg!r}")
    return check_int32(round(angle_deg * counts_per_rev / 360.0), what)


def counts_to_deg(counts: int, counts_per_rev: int) -> float:
    return counts * 360.0 / counts_per_rev


def l_deg_to_counts(l_deg: float, counts_per_rev: int) -> int:
    """Encoder counts of the primary axis, L folded into [-180, 180)."""
    if not math.isfinite(l_deg):
        raise InputError(f"L must be a finite number of degrees, got {l_deg!r}")
    counts = deg_to_counts(wrap_l_deg(l_deg), counts_per_rev, "L")
    return counts if counts < counts_per_rev // 2 else counts - counts_per_rev


def b_deg_to_counts(b_deg: float, counts_per_rev: int) -> int:
    """Encoder counts of the secondary axis; B must lie in [-90, 90] degrees."""
    if not math.isfinite(b_deg) or not -90.0 <= b_deg <= 90.0:
        raise InputError(f"B must be within [-90, 90] degrees, got {b_deg!r}")
    return deg_to_counts(b_deg, counts_per_rev, "B")


def decode_l_counts(counts: int, counts_per_rev: int) -> float:
    """L in degrees from counts read off the wire; counts outside one turn mean a bad frame."""
    if not -counts_per_rev // 2 <= counts < counts_per_rev // 2:
        raise BadFrameError(f"L encoder value {counts} counts is outside one turn ({counts_per_rev} counts)")
    return counts_to_deg(counts, counts_per_rev)


def decode_b_counts(counts: int, counts_per_rev: int) -> float:
    """B in degrees from counts read off the wire; |B| > 90 degrees means a bad frame."""
    if abs(counts) > counts_per_rev // 4:
        raise BadFrameError(f"B encoder value {counts} counts is beyond +-90 degrees ({counts_per_rev} counts/rev)")
    return counts_to_deg(counts, counts_per_rev)


def deg_s_to_microdeg_s(rate_deg_s: float, what: str = "rate") -> int:
    if not math.isfinite(rate_deg_s):
        raise InputError(f"{what} must be a finite number of degrees per second, got {rate_deg_s!r}")
    return check_int32(round(rate_deg_s * MICRODEG_PER_DEG), what)


def deg_to_microdeg(angle_deg: float, what: str = "angle") -> int:
    if not math.isfinite(angle_deg):
        raise InputError(f"{what} must be a finite number of degrees, got {angle_deg!r}")
    return check_int32(round(angle_deg * MICRODEG_PER_DEG), what)


def arcsec_to_mas(offset_arcsec: float) -> int:
    """Milli-arcseconds, clamped to the int32 range (a camera offset is never that large)."""
    return max(INT32_MIN, min(INT32_MAX, round(offset_arcsec * MAS_PER_ARCSEC)))


def split_int32(value: int) -> tuple[int, int]:
    """A signed 32-bit value as (high word, low word): big-endian word order ("ABCD")."""
    check_int32(value, "value")
    raw = value & 0xFFFFFFFF
    return raw >> 16, raw & 0xFFFF


def join_int32(high: int, low: int) -> int:
    raw = (high << 16) | low
    return raw - (1 << 32) if raw & 0x80000000 else raw


def split_uint64(value: int) -> tuple[int, int, int, int]:
    """An unsigned 64-bit value as four words, most significant first."""
    if not 0 <= value < 1 << 64:
        raise InputError(f"value {value} does not fit an unsigned 64-bit field")
    return (value >> 48) & 0xFFFF, (value >> 32) & 0xFFFF, (value >> 16) & 0xFFFF, value & 0xFFFF


def join_uint64(words) -> int:
    w0, w1, w2, w3 = words
    return (w0 << 48) | (w1 << 32) | (w2 << 16) | w3


# --- the encoder/status record both protocols carry ------------------------------------------
@dataclass(frozen=True, slots=True)
class EncoderBlock:
    """Encoders, clock and status as the device latched them, in wire units."""

    l_counts: int
    b_counts: int
    device_time_us: int
    status: StatusFlag
    fault: FaultCode
    watchdog_timeout_ms: int


def reading_from_block(block: EncoderBlock, counts_per_rev_l: int, counts_per_rev_b: int) -> EncoderReading:
    """The EncoderReading in degrees; counts outside the axis range raise BadFrameError."""
    return EncoderReading(l_deg=decode_l_counts(block.l_counts, counts_per_rev_l),
                          b_deg=decode_b_counts(block.b_counts, counts_per_rev_b),
                          device_time_s=block.device_time_us / US_PER_S,
                          status=block.status, fault=block.fault)


_ALL_STATUS_BITS = 0
for _flag in StatusFlag:
    _ALL_STATUS_BITS |= int(_flag)


def check_status_word(word: int, what: str) -> StatusFlag:
    """The status word as flags; undefined bits mean a garbled reply."""
    unknown = word & ~_ALL_STATUS_BITS
    if unknown or word < 0:
        raise BadFrameError(f"{what}: status word 0x{word:04X} has undefined bits 0x{unknown:04X}")
    return StatusFlag(word)


def check_fault_code(code: int, what: str) -> FaultCode:
    try:
        return FaultCode(code)
    except ValueError as exc:
        raise BadFrameError(f"{what}: unknown fault code {code}") from exc


# --- the camera record both protocols carry ---------------------------------------------------
@dataclass(frozen=True, slots=True)
class CameraBlock:
    """A star-camera result in wire units: offset, status, sequence, and the latch at exposure."""

    dx_mas: int
    dy_mas: int
    status: CameraStatus
    sequence: int
    l_counts: int
    b_counts: int
    device_time_us: int


def camera_offset_from_block(block: CameraBlock, counts_per_rev_l: int, counts_per_rev_b: int) -> CameraOffset:
    """The CameraOffset in arcsec and degrees; impossible angles raise BadFrameError."""
    ok = block.status == CameraStatus.OK
    return CameraOffset(dx_arcsec=block.dx_mas / MAS_PER_ARCSEC if ok else math.nan,
                        dy_arcsec=block.dy_mas / MAS_PER_ARCSEC if ok else math.nan,
                        status=block.status, sequence=block.sequence,
                        l_deg=decode_l_counts(block.l_counts, counts_per_rev_l),
                        b_deg=decode_b_counts(block.b_counts, counts_per_rev_b),
                        device_time_s=block.device_time_us / US_PER_S)


def check_camera_status(value: int, what: str) -> CameraStatus:
    try:
        return CameraStatus(value)
    except ValueError as exc:
        raise BadFrameError(f"{what}: unknown camera status {value}") from exc


def trusted_reading(reading: EncoderReading, device: str) -> EncoderReading:
    """``reading``, unless the device flags an encoder as stale (stuck): then DeviceFaultError."""
    if reading.status & StatusFlag.ENCODER_STALE:
        raise DeviceFaultError(f"the {device} reports a stale (stuck) encoder; "
                               "its angles cannot be trusted", code=int(FaultCode.ENCODER_STUCK))
    return reading
