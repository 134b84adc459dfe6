"""The xymount ASCII line protocol: pure framing, encode and decode (no I/O).

One request line, one reply line.  A line is ``BODY*CCCC`` followed by CR LF, where ``BODY``
is printable ASCII (tokens separated by single spaces, first token the verb) and ``CCCC`` is
the CRC-16/MODBUS of the ``BODY`` bytes as four upper-case hex digits.  Numbers are decimal
integers in the same units as the Modbus register map: encoder counts, micro-degrees per
second, micro-degrees, milli-arcseconds, microseconds; the status word is four hex digits.

==============================  ======================================================
request                         reply
==============================  ======================================================
``ENC``                         ``ENC l_counts b_counts time_us status fault``
``STAT``                        ``STAT status fault time_us watchdog_ms``
``INFO``                        ``INFO vendor model firmware cpr_l cpr_b version caps``
``POS l_counts b_counts``       ``OK POS``
``RATE l_udeg_s b_udeg_s``      ``OK RATE``
``TRK l b l_udeg_s b_udeg_s``    ``OK TRK`` (follow a trajectory, see docs/protocol.md)
``STOP``                        ``OK STOP``
``RST``                         ``OK RST``
``HB``                          ``OK HB``
``WDT timeout_ms``              ``OK WDT``
``CAM star_l_udeg star_b_udeg`` ``CAM status seq dx_mas dy_mas l b time_us``
``CYC kind l b l_udeg_s b_udeg_s``  ``ENC ...`` as for ``ENC`` (the cycle transaction)
==============================  ======================================================

``CYC`` is a whole command cycle on one line, for devices whose capability bits say so (bit 1):
the device takes the command ``kind`` (0: none, 2: position ``l b``, 5: trajectory ``l b
l_udeg_s b_udeg_s``, the Modbus command codes; unused fields are 0), feeds its watchdog, then
latches the encoders and replies as to ``ENC``.

Any request may instead be answered ``ERR code fault message...`` (see :class:`ErrorCode`).
A request may start with a transaction tag ``@N`` (N in 0..65535), which the device copies to
the front of its reply (``@7 ENC`` -> ``@7 ENC ...``); the driver always tags, so a late reply
to an earlier request is recognised and skipped rather than taken for the current answer.
A line that fails its checksum, is cut short or does not parse raises
:class:`~service.errors.BadFrameError`: it is never turned into an angle.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from drivers.base import DeviceInfo, FaultCode
from drivers.codec_common import (CameraBlock, EncoderBlock, check_camera_status, check_fault_code,
                                  check_status_word, crc16_modbus)
from service.errors import BadFrameError, DeviceFaultError, InputError, LimitError, LinkError

MAX_LINE_BYTES = 128
TERMINATOR = b"\r\n"


class ErrorCode(enum.IntEnum):
    """The ``code`` of an ``ERR`` reply."""

    UNKNOWN_COMMAND = 1
    BAD_ARGUMENT = 2  # wrong number of arguments, or not integers
    LIMIT = 3  # a setpoint outside the axis limits
    FAULT_LATCHED = 4  # refused because a fault is latched (the fault field says which)
    BAD_CHECKSUM = 5  # the request line failed its checksum


class ProtocolError(InputError):
    """A request the device does not understand (the device answers it with ``ERR``)."""

    def __init__(self, code: ErrorCode, message: str) -> None:
        self.code = code
        super().__init__(message)


#: verb -> number of integer arguments of the request
REQUEST_ARITY = {"ENC": 0, "STAT": 0, "INFO": 0, "POS": 2, "RATE": 2, "TRK": 4, "STOP": 0, "RST": 0,
                 "HB": 0, "WDT": 1, "CAM": 2, "CYC": 5}

#: The ``kind`` field of a ``CYC`` request (the Modbus command codes).
CYC_NONE, CYC_POSITION, CYC_TRACK = 0, 2, 5


# --- framing ----------------------------------------------------------------------------------
def frame(body: str) -> bytes:
    """``BODY*CCCC\\r\\n`` for a line body."""
    raw = body.encode("ascii")
    if b"*" in raw or b"\r" in raw or b"\n" in raw:
        raise InputError(f"a line body may not contain '*', CR or LF: {body!r}")
    line = raw + b"*%04X" % crc16_modbus(raw) + TERMINATOR
    if len(line) > MAX_LINE_BYTES:
        raise InputError(f"line of {len(line)} bytes is longer than {MAX_LINE_BYTES}")
    return line


def unframe(line: bytes) -> str:
    """The checked body of one received line (with or without its CR LF)."""
    if len(line) > MAX_LINE_BYTES:
        raise BadFrameError(f"line of {len(line)} bytes is longer than {MAX_LINE_BYTES}")
    if not line.endswith(b"\n"):
        raise BadFrameError(f"line {line!r} is cut short (no line end)")
    text = line.rstrip(b"\r\n")
    body, star, checksum = text.rpartition(b"*")
    if not star or len(checksum) != 4:
        raise BadFrameError(f"line {line!r} has no '*CCCC' checksum")
    # Exactly four upper-case hex digits, as the protocol writes them: int(x, 16) alone would also
    # take lower case, a sign or spaces, so a flipped bit could pass as the same number.
    if not all(c in b"0123456789ABCDEF" for c in checksum):
        raise BadFrameError(f"line {line!r}: checksum {checksum!r} is not four upper-case hex digits")
    received = int(checksum, 16)
    expected = crc16_modbus(body)
    if received != expected:
        raise BadFrameError(f"line {line!r}: checksum {received:04X} does not match the body "
                            f"(expected {expected:04X}); the line was garbled")
    try:
        decoded = body.decode("ascii")
    except UnicodeDecodeError as exc:  # cannot pass the CRC by chance often, but be exact
        raise BadFrameError(f"line {line!r} is not ASCII") from exc
    if not decoded or not decoded.isprintable():
        raise BadFrameError(f"line {line!r} has an empty or unprintable body")
    return decoded


# --- requests (controller -> device) ----------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Request:
    verb: str
    args: tuple[int, ...] = ()
    tag: int | None = None


MAX_TAG = 0xFFFF


def encode_request(verb: str, *args: int, tag: int | None = None) -> bytes:
    if REQUEST_ARITY.get(verb) != len(args):
        raise InputError(f"request {verb!r} takes {REQUEST_ARITY.get(verb)} arguments, got {len(args)}")
    words = [verb, *(str(int(a)) for a in args)]
    if tag is not None:
        if not 0 <= tag <= MAX_TAG:
            raise InputError(f"transaction tag {tag} is outside 0..{MAX_TAG}")
        words.insert(0, f"@{tag}")
    return frame(" ".join(words))


def _split_tag(tokens: list[str]) -> tuple[int | None, list[str]]:
    if tokens and tokens[0].startswith("@"):
        digits = tokens[0][1:]
        if not digits.isdigit() or int(digits) > MAX_TAG:
            raise BadFrameError(f"bad transaction tag {tokens[0]!r}")
        return int(digits), tokens[1:]
    return None, tokens


def decode_request(line: bytes) -> Request:
    """Device side: the request on a line.

    Raises BadFrameError for a garbled line and ProtocolError for one that is well framed but
    not a valid request.
    """
    tag, tokens = _split_tag(unframe(line).split(" "))
    if not tokens:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, "a tag without a command")
    verb, raw_args = tokens[0], tokens[1:]
    if verb not in REQUEST_ARITY:
        raise ProtocolError(ErrorCode.UNKNOWN_COMMAND, f"unknown command {verb!r}")
    if len(raw_args) != REQUEST_ARITY[verb]:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT,
                            f"{verb} takes {REQUEST_ARITY[verb]} arguments, got {len(raw_args)}")
    try:
        args = tuple(int(a) for a in raw_args)
    except ValueError as exc:
        raise ProtocolError(ErrorCode.BAD_ARGUMENT, f"{verb}: arguments must be integers") from exc
    return Request(verb, args, tag)


# --- replies (device -> controller) -----------------------------------------------------------
def _tagged(body: str, tag: int | None) -> bytes:
    return frame(body if tag is None else f"@{tag} {body}")


def encode_ok(verb: str, tag: int | None = None) -> bytes:
    return _tagged(f"OK {verb}", tag)


def encode_error(code: ErrorCode, message: str, fault: FaultCode = FaultCode.NONE,
                 tag: int | None = None) -> bytes:
    clean = " ".join(message.replace("*", " ").split())[:80]
    return _tagged(f"ERR {int(code)} {int(fault)} {clean}", tag)


def encode_encoder_reply(block: EncoderBlock, tag: int | None = None) -> bytes:
    return _tagged(f"ENC {block.l_counts} {block.b_counts} {block.device_time_us} "
                   f"{int(block.status):04X} {int(block.fault)}", tag)


def encode_status_reply(block: EncoderBlock, tag: int | None = None) -> bytes:
    return _tagged(f"STAT {int(block.status):04X} {int(block.fault)} {block.device_time_us} "
                   f"{block.watchdog_timeout_ms}", tag)


def encode_info_reply(info: DeviceInfo, capabilities: int, tag: int | None = None) -> bytes:
    for text in (info.vendor, info.model, info.firmware):
        if not text or " " in text:
            raise InputError(f"device information field {text!r} must be one non-empty word")
    return _tagged(f"INFO {info.vendor} {info.model} {info.firmware} {info.counts_per_rev_l} "
                   f"{info.counts_per_rev_b} {info.protocol_version} {capabilities}", tag)


def encode_camera_reply(block: CameraBlock, tag: int | None = None) -> bytes:
    return _tagged(f"CAM {int(block.status)} {block.sequence} {block.dx_mas} {block.dy_mas} "
                   f"{block.l_counts} {block.b_counts} {block.device_time_us}", tag)


def reply_tag(line: bytes) -> int | None:
    """The transaction tag of a reply line (checked), or None if it carries none."""
    tag, _ = _split_tag(unframe(line).split(" "))
    return tag


def _reply_tokens(line: bytes, verb: str, n_fields: int, request: str | None = None) -> list[str]:
    """The fields of a ``verb`` reply to ``request`` (default ``verb``); ERR raises the project error."""
    _tag, tokens = _split_tag(unframe(line).split(" "))
    if not tokens:
        raise BadFrameError(f"reply {line!r} has a tag but no content")
    if tokens[0] == "ERR":
        raise reply_error(tokens, request or verb)
    if tokens[0] != verb:
        raise BadFrameError(f"expected a {verb} reply, got {' '.join(tokens)[:60]!r}")
    if len(tokens) != n_fields + 1:
        raise BadFrameError(f"{verb} reply has {len(tokens) - 1} fields, expected {n_fields}")
    return tokens[1:]


def reply_error(tokens: list[str], request: str) -> LinkError | InputError:
    """The project error for the tokens of an ``ERR code fault message`` reply."""
    if len(tokens) < 3:
        return BadFrameError(f"malformed ERR reply to {request}: {' '.join(tokens)!r}")
    try:
        code, fault_value = int(tokens[1]), int(tokens[2])
    except ValueError:
        return BadFrameError(f"malformed ERR reply to {request}: {' '.join(tokens)!r}")
    message = " ".join(tokens[3:]) or "no reason given"
    if code == ErrorCode.FAULT_LATCHED:
        try:
            fault = FaultCode(fault_value)
        except ValueError:
            return BadFrameError(f"ERR reply to {request} names unknown fault code {fault_value}")
        return DeviceFaultError(f"device refused {request}: fault {fault.name} is latched ({message}); "
                                "clear its cause, then reset the fault", code=int(fault))
    if code == ErrorCode.LIMIT:
        return LimitError(f"device refused {request}: {message}")
    if code == ErrorCode.BAD_CHECKSUM:
        return BadFrameError(f"device received a garbled {request} request: {message}")
    return LinkError(f"device rejected {request} (error {code}): {message}")


def _ints(fields: list[str], verb: str) -> list[int]:
    try:
        return [int(f) for f in fields]
    except ValueError as exc:
        raise BadFrameError(f"{verb} reply has a field that is not an integer: {fields}") from exc


def _hex_status(field: str, verb: str):
    if len(field) != 4:
        raise BadFrameError(f"{verb} reply: status {field!r} is not four hex digits")
    try:
        return check_status_word(int(field, 16), f"{verb} reply")
    except ValueError as exc:
        raise BadFrameError(f"{verb} reply: status {field!r} is not hexadecimal") from exc


def decode_encoder_reply(line: bytes, request: str = "ENC") -> EncoderBlock:
    """The ENC reply (to ``ENC``, or to the ``CYC`` cycle transaction: name it in ``request``)."""
    f = _reply_tokens(line, "ENC", 5, request)
    l_counts, b_counts, time_us = _ints(f[:3], "ENC")
    status = _hex_status(f[3], "ENC")
    (fault,) = _ints(f[4:], "ENC")
    if time_us < 0:
        raise BadFrameError(f"ENC reply: negative device time {time_us}")
    return EncoderBlock(l_counts, b_counts, time_us, status, check_fault_code(fault, "ENC reply"), 0)


def decode_status_reply(line: bytes) -> EncoderBlock:
    """The STAT reply as an EncoderBlock whose counts are zero (STAT carries no angles)."""
    f = _reply_tokens(line, "STAT", 4)
    status = _hex_status(f[0], "STAT")
    fault, time_us, watchdog_ms = _ints(f[1:], "STAT")
    return EncoderBlock(0, 0, time_us, status, check_fault_code(fault, "STAT reply"), watchdog_ms)


def decode_info_reply(line: bytes) -> tuple[DeviceInfo, int]:
    f = _reply_tokens(line, "INFO", 7)
    cpr_l, cpr_b, version, caps = _ints(f[3:], "INFO")
    if cpr_l < 4 or cpr_b < 4:
        raise BadFrameError(f"INFO reply: impossible encoder scales {cpr_l}, {cpr_b} counts/rev")
    return DeviceInfo(vendor=f[0], model=f[1], firmware=f[2], counts_per_rev_l=cpr_l,
                      counts_per_rev_b=cpr_b, protocol_version=version), caps


def decode_ok_reply(line: bytes, verb: str) -> None:
    f = _reply_tokens(line, "OK", 1, verb)
    if f[0] != verb:
        raise BadFrameError(f"expected 'OK {verb}', got 'OK {f[0]}'")


def decode_camera_reply(line: bytes) -> CameraBlock:
    status_value, sequence, dx_mas, dy_mas, l_counts, b_counts, time_us = _ints(
        _reply_tokens(line, "CAM", 7), "CAM")
    if time_us < 0:
        raise BadFrameError(f"CAM reply: negative device time {time_us}")
    return CameraBlock(dx_mas, dy_mas, check_camera_status(status_value, "CAM reply"), sequence,
                       l_counts, b_counts, time_us)
