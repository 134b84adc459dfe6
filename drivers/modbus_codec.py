"""The xymount Modbus register map, and pure encode/decode functions for it (no I/O).

All data are **holding registers** (read with function 3, written with 6 or 16, or both in one
request with function 23, the cycle transaction: see ``encode_exchange_write``), addressed from
0 as on the wire (the "protocol address").  32-bit values take two registers in **big-endian
word order** (high word at the lower address, "ABCD"), 64-bit values four.  The full table with
units and access is in ``docs/protocol.md``; in short:

========  ====  =======================================================================
address   regs  content
========  ====  =======================================================================
0         1     magic 0x5859 ("XY")                                              (ro)
1         1     protocol version                                                  (ro)
2, 4      2+2   encoder counts per revolution, L then B (uint32)                  (ro)
6         1     firmware version, major << 8 | minor                              (ro)
7         1     capability bits (bit 0: star camera, bit 1: cycle transaction)    (ro)
8, 12     4+4   vendor and model, 8 ASCII characters each, NUL padded            (ro)
32        12    encoder block: L, B counts (int32), device time us (uint64),
                status word, fault code, watchdog timeout ms, CRC-16             (ro)
48        15    camera result: dx, dy mas (int32), camera status, sequence,
                L, B counts (int32) and device time us (uint64) at the exposure, CRC (ro)
64        9     motion: L, B position setpoints counts (int32), L, B rate
                setpoints micro-deg/s (int32), command word (written last)       (rw)
73        1     heartbeat: any write feeds the watchdog                           (rw)
74        1     watchdog timeout in ms of device time (0 = off)                   (rw)
76        5     camera request: star L, B micro-deg (int32), trigger              (rw)
========  ====  =======================================================================

The encoder and camera blocks end with a CRC-16/MODBUS over the block's other registers (as
big-endian bytes).  Modbus TCP has no checksum of its own above TCP's, and a drive's firmware
or a gateway can garble data behind a valid RTU CRC; the block CRC makes such a reply a
:class:`~service.errors.BadFrameError` instead of a wrong angle.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

# The capability bits of register 7 are shared with the line protocol's INFO reply.
from drivers.base import CAPABILITY_CAMERA, CAPABILITY_EXCHANGE, DeviceInfo, FaultCode  # noqa: F401
from drivers.codec_common import (CameraBlock, EncoderBlock, check_camera_status, check_fault_code,
                                  check_status_word,
                                  crc16_modbus, join_int32, join_uint64, registers_to_bytes,
                                  split_int32, split_uint64)
from service.errors import (BadFrameError, DeviceFaultError, InputError, LimitError,
                            LinkDownError, LinkError)

MAGIC = 0x5859  # "XY"
PROTOCOL_VERSION = 1
DEVICE_ID = 1  # default Modbus unit / slave id

# --- addresses (protocol addresses, from 0) ---------------------------------------------------
INFO_ADDRESS, INFO_COUNT = 0, 16
ENCODER_ADDRESS, ENCODER_COUNT = 32, 12
CAMERA_RESULT_ADDRESS, CAMERA_RESULT_COUNT = 48, 15
MOTION_ADDRESS, MOTION_COUNT = 64, 9  # setpoints 64..71, command word 72
COMMAND_ADDRESS = 72
HEARTBEAT_ADDRESS = 73
WATCHDOG_TIMEOUT_ADDRESS = 74
CAMERA_REQUEST_ADDRESS, CAMERA_REQUEST_COUNT = 76, 5  # star L 76-77, star B 78-79, trigger 80
CAMERA_TRIGGER_ADDRESS = 80
CONTROL_ADDRESS, CONTROL_COUNT = 64, 17  # the whole read-write area 64..80


# The cycle transaction (function 23): one request writes the motion block and the heartbeat
# (64..73, or the heartbeat 73 alone) and reads the encoder block (32..43).
FC_READ_WRITE_MULTIPLE = 0x17
EXCHANGE_WRITE_ADDRESS, EXCHANGE_WRITE_COUNT = MOTION_ADDRESS, MOTION_COUNT + 1

# Modbus exception codes the device uses (Modbus application protocol, section 7).
EXC_ILLEGAL_FUNCTION = 0x01
EXC_ILLEGAL_ADDRESS = 0x02
EXC_ILLEGAL_VALUE = 0x03  # setpoint beyond the axis limits, bad command code
EXC_DEVICE_FAILURE = 0x04  # refused: a fault is latched (read the fault code)
EXC_GATEWAY_PATH_UNAVAILABLE = 0x0A
EXC_GATEWAY_NO_RESPONSE = 0x0B  # e.g. a unit id the server does not have


class Command(enum.IntEnum):
    """Values of the command word (register 72)."""

    NONE = 0
    STOP = 1  # decelerate both axes to rest
    MOVE_POSITION = 2  # servo to the position setpoints
    MOVE_RATE = 3  # drive at the rate setpoints
    RESET_FAULT = 4  # clear a latched fault (refused while its cause is present)
    MOVE_TRACK = 5  # follow a trajectory: the position setpoints at the latest encoder latch, moving at the rates


# --- device information -----------------------------------------------------------------------
def _encode_text(text: str, n_registers: int) -> list[int]:
    raw = text.encode("ascii", "replace")[: 2 * n_registers].ljust(2 * n_registers, b"\0")
    return [int.from_bytes(raw[i:i + 2], "big") for i in range(0, len(raw), 2)]


def _decode_text(registers) -> str:
    raw = registers_to_bytes(registers).rstrip(b"\0")
    try:
        return raw.decode("ascii")
    except UnicodeDecodeError as exc:
        raise BadFrameError(f"device information text {raw!r} is not ASCII") from exc


def encode_info(info: DeviceInfo, capabilities: int = CAPABILITY_CAMERA) -> list[int]:
    """The 16 information registers (0..15) for a device."""
    major, _, minor = info.firmware.partition(".")
    regs = [MAGIC, info.protocol_version,
            *split_int32(info.counts_per_rev_l), *split_int32(info.counts_per_rev_b),
            (int(major or 0) & 0xFF) << 8 | (int(minor or 0) & 0xFF), capabilities,
            *_encode_text(info.vendor, 4), *_encode_text(info.model, 4)]
    assert len(regs) == INFO_COUNT
    return regs


def decode_info(registers) -> tuple[DeviceInfo, int]:
    """(DeviceInfo, capability bits) from registers 0..15."""
    _check_count(registers, INFO_COUNT, "device information")
    if registers[0] != MAGIC:
        raise BadFrameError(f"register 0 holds 0x{registers[0]:04X}, not the xymount magic "
                            f"0x{MAGIC:04X}: this is not an xymount-protocol device")
    cpr_l = join_int32(registers[2], registers[3])
    cpr_b = join_int32(registers[4], registers[5])
    if cpr_l < 4 or cpr_b < 4:
        raise BadFrameError(f"device reports impossible encoder scales {cpr_l}, {cpr_b} counts/rev")
    info = DeviceInfo(vendor=_decode_text(registers[8:12]), model=_decode_text(registers[12:16]),
                      firmware=f"{registers[6] >> 8}.{registers[6] & 0xFF}",
                      counts_per_rev_l=cpr_l, counts_per_rev_b=cpr_b,
                      protocol_version=registers[1])
    return info, registers[7]


# --- encoder / status block -------------------------------------------------------------------
def encode_encoder_block(block: EncoderBlock) -> list[int]:
    """Registers 32..43 for the device to serve."""
    regs = [*split_int32(block.l_counts), *split_int32(block.b_counts),
            *split_uint64(block.device_time_us), int(block.status) & 0xFFFF,
            int(block.fault) & 0xFFFF, block.watchdog_timeout_ms & 0xFFFF]
    regs.append(crc16_modbus(registers_to_bytes(regs)))
    return regs


def decode_encoder_block(registers) -> EncoderBlock:
    """Check and unpack registers 32..43; a short or garbled block raises BadFrameError."""
    _check_count(registers, ENCODER_COUNT, "encoder block")
    _check_crc(registers, "encoder block")
    status = check_status_word(registers[8], "encoder block")
    fault = check_fault_code(registers[9], "encoder block")
    return EncoderBlock(l_counts=join_int32(registers[0], registers[1]),
                        b_counts=join_int32(registers[2], registers[3]),
                        device_time_us=join_uint64(registers[4:8]),
                        status=status, fault=fault,
                        watchdog_timeout_ms=registers[10])


# --- camera -----------------------------------------------------------------------------------
def encode_camera_result(block: CameraBlock) -> list[int]:
    """Registers 48..62 for the device to serve."""
    regs = [*split_int32(block.dx_mas), *split_int32(block.dy_mas), int(block.status), block.sequence & 0xFFFF,
            *split_int32(block.l_counts), *split_int32(block.b_counts), *split_uint64(block.device_time_us)]
    regs.append(crc16_modbus(registers_to_bytes(regs)))
    return regs


def decode_camera_result(registers) -> CameraBlock:
    """Check and unpack registers 48..62; a short or garbled block raises BadFrameError."""
    _check_count(registers, CAMERA_RESULT_COUNT, "camera result")
    _check_crc(registers, "camera result")
    return CameraBlock(dx_mas=join_int32(registers[0], registers[1]), dy_mas=join_int32(registers[2], registers[3]),
                       status=check_camera_status(registers[4], "camera result"), sequence=registers[5],
                       l_counts=join_int32(registers[6], registers[7]), b_counts=join_int32(registers[8], registers[9]),
                       device_time_us=join_uint64(registers[10:14]))


def encode_camera_request(star_l_microdeg: int, star_b_microdeg: int) -> list[int]:
    """Registers 76..80: the star's true L, B and the trigger (written in one request)."""
    return [*split_int32(star_l_microdeg), *split_int32(star_b_microdeg), 1]


def decode_camera_request(registers) -> tuple[int, int]:
    """(star L, star B) in micro-degrees from registers 76..79."""
    _check_count(registers, CAMERA_REQUEST_COUNT - 1, "camera request", at_least=True)
    return join_int32(registers[0], registers[1]), join_int32(registers[2], registers[3])


# --- motion -----------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class MotionRequest:
    command: Command
    l_counts: int = 0
    b_counts: int = 0
    l_rate_microdeg_s: int = 0
    b_rate_microdeg_s: int = 0


def encode_motion(request: MotionRequest) -> list[int]:
    """Registers 64..72 (setpoints, then the command word), for one write-multiple request."""
    return [*split_int32(request.l_counts), *split_int32(request.b_counts),
            *split_int32(request.l_rate_microdeg_s), *split_int32(request.b_rate_microdeg_s),
            int(request.command)]


def decode_motion(registers) -> MotionRequest:
    """The device side: a MotionRequest from the register image 64..72.

    Raises InputError for an unknown command code (the device answers ILLEGAL_VALUE).
    """
    _check_count(registers, MOTION_COUNT, "motion block")
    try:
        command = Command(registers[8])
    except ValueError as exc:
        raise InputError(f"unknown command code {registers[8]}") from exc
    return MotionRequest(command=command,
                         l_counts=join_int32(registers[0], registers[1]),
                         b_counts=join_int32(registers[2], registers[3]),
                         l_rate_microdeg_s=join_int32(registers[4], registers[5]),
                         b_rate_microdeg_s=join_int32(registers[6], registers[7]))


# --- the cycle transaction (function 23) -------------------------------------------------------
def encode_exchange_write(request: MotionRequest | None, heartbeat: int) -> tuple[int, list[int]]:
    """(write address, registers) of a cycle transaction.

    With a motion request: the setpoints, the command word and the heartbeat (64..73), so the
    device takes the command and feeds its watchdog in one write; without one, the heartbeat
    (73) alone.  Function 23 performs its write before its read, so the encoders come back
    latched after the command was taken.
    """
    if not 0 <= heartbeat <= 0xFFFF:
        raise InputError(f"heartbeat counter {heartbeat} is not a 16-bit word")
    if request is None:
        return HEARTBEAT_ADDRESS, [heartbeat]
    return EXCHANGE_WRITE_ADDRESS, [*encode_motion(request), heartbeat]


def encode_exchange_pdu(write_address: int, values: list[int]) -> bytes:
    """The function-23 request PDU of a cycle transaction, as it goes on the wire.

    Function code, read address and count (the encoder block), write address, count and byte
    count, then the registers, all big-endian (Modbus application protocol, section 6.17).
    """
    if not 1 <= len(values) <= 121:
        raise InputError(f"function 23 writes 1 to 121 registers, not {len(values)}")
    for value in values:
        if not 0 <= value <= 0xFFFF:
            raise InputError(f"register value {value} is not a 16-bit word")
    head = bytes([FC_READ_WRITE_MULTIPLE]) + ENCODER_ADDRESS.to_bytes(2, "big") + ENCODER_COUNT.to_bytes(2, "big")
    head += write_address.to_bytes(2, "big") + len(values).to_bytes(2, "big") + bytes([2 * len(values)])
    return head + registers_to_bytes(values)


def decode_exchange_reply_pdu(pdu: bytes) -> EncoderBlock:
    """The encoder block from a function-23 reply PDU (function, byte count, registers).

    An exception reply (function 0x97) raises the project error for its code.
    """
    if len(pdu) >= 2 and pdu[0] == FC_READ_WRITE_MULTIPLE | 0x80:
        raise exception_error(pdu[1], "the cycle transaction")
    if len(pdu) < 2 or pdu[0] != FC_READ_WRITE_MULTIPLE:
        raise BadFrameError(f"not a function-23 reply: {pdu[:4].hex()}")
    if pdu[1] != 2 * ENCODER_COUNT or len(pdu) != 2 + pdu[1]:
        raise BadFrameError(f"function-23 reply carries {len(pdu) - 2} bytes (byte count {pdu[1]}), "
                            f"expected {2 * ENCODER_COUNT}")
    registers = [int.from_bytes(pdu[i:i + 2], "big") for i in range(2, len(pdu), 2)]
    return decode_encoder_block(registers)


# --- errors -----------------------------------------------------------------------------------
def exception_error(exception_code: int, what: str, fault: FaultCode = FaultCode.NONE) -> LinkError | InputError:
    """The project error for a Modbus exception reply to ``what``."""
    if exception_code == EXC_DEVICE_FAILURE:
        if fault == FaultCode.NONE:
            return DeviceFaultError(f"device refused {what} with a device-failure exception but reports "
                                    "no latched fault: check the unit id, or the device is failing")
        return DeviceFaultError(f"device refused {what}: a fault is latched ({fault.name}); "
                                "clear its cause, then reset the fault", code=int(fault))
    if exception_code == EXC_ILLEGAL_VALUE:
        return LimitError(f"device refused {what}: a value is outside the device's limits")
    if exception_code == EXC_ILLEGAL_ADDRESS:
        return BadFrameError(f"device refused {what}: illegal register address "
                             "(wrong device, or a different register map)")
    if exception_code in (EXC_GATEWAY_PATH_UNAVAILABLE, EXC_GATEWAY_NO_RESPONSE):
        return LinkDownError(f"{what}: no device answers at this unit id (Modbus exception "
                             f"{exception_code}: the gateway or server has no such device)")
    return LinkError(f"device answered {what} with Modbus exception code {exception_code}")


def _check_count(registers, expected: int, what: str, at_least: bool = False) -> None:
    n = len(registers)
    if n < expected or (n != expected and not at_least):
        raise BadFrameError(f"{what}: expected {expected} registers, got {n}")
    for value in registers:
        if not 0 <= value <= 0xFFFF:
            raise BadFrameError(f"{what}: register value {value} is not a 16-bit word")


def _check_crc(registers, what: str) -> None:
    expected = crc16_modbus(registers_to_bytes(registers[:-1]))
    if registers[-1] != expected:
        raise BadFrameError(f"{what}: CRC 0x{registers[-1]:04X} does not match the data "
                            f"(expected 0x{expected:04X}); the reply was garbled")
