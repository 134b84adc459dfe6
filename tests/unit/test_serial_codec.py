"""The ASCII line protocol codec: golden lines, checksums, tags, and garbled lines refused."""

from __future__ import annotations

import dataclasses

import pytest

from drivers import serial_codec as sc
from drivers.base import CameraStatus, DeviceInfo, FaultCode, StatusFlag
from drivers.codec_common import CameraBlock, EncoderBlock, crc16_modbus
from service.errors import BadFrameError, DeviceFaultError, InputError, LimitError, LinkError

BLOCK = EncoderBlock(l_counts=123456, b_counts=-654321, device_time_us=10_000_000,
                     status=StatusFlag.READY | StatusFlag.IN_POSITION, fault=FaultCode.NONE,
                     watchdog_timeout_ms=1000)

# Golden lines (the same examples as docs/protocol.md).
ENC_REQUEST = b"@7 ENC*5B95\r\n"
ENC_REPLY = b"@7 ENC 123456 -654321 10000000 0009 0*B497\r\n"


def test_frame_golden():
    assert sc.frame("ENC") == b"ENC*4414\r\n"
    assert sc.encode_request("ENC", tag=7) == ENC_REQUEST
    assert sc.encode_request("POS", 1_000_000, -200_000, tag=8) == b"@8 POS 1000000 -200000*68CD\r\n"
    assert sc.encode_request("RATE", 15_000, -15_000) == b"RATE 15000 -15000*B237\r\n"
    assert sc.encode_encoder_reply(BLOCK, tag=7) == ENC_REPLY
    assert sc.encode_ok("POS", tag=8) == b"@8 OK POS*AECD\r\n"
    # the checksum is the CRC-16/MODBUS of the body, four upper-case hex digits
    assert ENC_REPLY.endswith(b"*%04X\r\n" % crc16_modbus(ENC_REPLY.split(b"*")[0]))


def test_request_decoding():
    assert sc.decode_request(ENC_REQUEST) == sc.Request("ENC", (), 7)
    assert sc.decode_request(b"POS 5 -6*" + b"%04X" % crc16_modbus(b"POS 5 -6") + b"\n") == sc.Request("POS", (5, -6))
    with pytest.raises(sc.ProtocolError) as unknown:
        sc.decode_request(sc.frame("FLY 1 2"))
    assert unknown.value.code == sc.ErrorCode.UNKNOWN_COMMAND
    with pytest.raises(sc.ProtocolError) as arity:
        sc.decode_request(sc.frame("POS 1"))
    assert arity.value.code == sc.ErrorCode.BAD_ARGUMENT
    with pytest.raises(sc.ProtocolError, match="integers"):
        sc.decode_request(sc.frame("POS 1 2.5"))
    with pytest.raises(InputError):
        sc.encode_request("POS", 1)


def test_reply_decoding_round_trips():
    # ENC carries no watchdog setting (STAT does)
    assert sc.decode_encoder_reply(ENC_REPLY) == dataclasses.replace(BLOCK, watchdog_timeout_ms=0)
    assert sc.reply_tag(ENC_REPLY) == 7
    assert sc.reply_tag(sc.encode_encoder_reply(BLOCK)) is None
    status = sc.decode_status_reply(sc.encode_status_reply(BLOCK, tag=3))
    assert (status.status, status.fault, status.device_time_us, status.watchdog_timeout_ms) == (
        BLOCK.status, BLOCK.fault, BLOCK.device_time_us, 1000)
    info = DeviceInfo("xymount", "SIM-XY", "1.0", 1 << 26, 1 << 26)
    assert sc.decode_info_reply(sc.encode_info_reply(info, 1)) == (info, 1)
    camera = CameraBlock(1234, -5678, CameraStatus.OK, 3, 123456, -654321, 10_000_000)
    line = sc.encode_camera_reply(camera, tag=9)
    assert line == b"@9 CAM 1 3 1234 -5678 123456 -654321 10000000*%04X\r\n" % crc16_modbus(line.split(b"*")[0])
    assert sc.decode_camera_reply(line) == camera
    with pytest.raises(BadFrameError, match="unknown camera status"):
        sc.decode_camera_reply(sc.frame("CAM 9 3 1 2 3 4 5"))
    with pytest.raises(BadFrameError, match="fields"):
        sc.decode_camera_reply(sc.frame("CAM 1 3 1234 -5678"))
    sc.decode_ok_reply(sc.encode_ok("STOP"), "STOP")
    with pytest.raises(BadFrameError, match="expected 'OK POS'"):
        sc.decode_ok_reply(sc.encode_ok("STOP"), "POS")


def test_every_changed_character_fails_the_checksum():
    body_end = ENC_REPLY.index(b"*")
    for i in range(len(ENC_REPLY) - 2):  # every byte except the CR LF
        for flip in (0x01, 0x10):
            garbled = ENC_REPLY[:i] + bytes([ENC_REPLY[i] ^ flip]) + ENC_REPLY[i + 1:]
            with pytest.raises(BadFrameError):
                sc.decode_encoder_reply(garbled)
    assert body_end > 0


def test_cut_lines_are_bad_frames():
    for n in range(len(ENC_REPLY) - 1):
        with pytest.raises(BadFrameError):
            sc.decode_encoder_reply(ENC_REPLY[:n])
    with pytest.raises(BadFrameError, match="no '\\*CCCC' checksum"):
        sc.unframe(b"ENC 1 2 3 0001 0\r\n")
    with pytest.raises(BadFrameError, match="longer than"):
        sc.unframe(b"A" * 200 + b"\n")


def test_well_framed_but_wrong_replies_are_bad_frames():
    with pytest.raises(BadFrameError, match="expected a ENC reply"):
        sc.decode_encoder_reply(sc.encode_ok("POS"))
    with pytest.raises(BadFrameError, match="fields"):
        sc.decode_encoder_reply(sc.frame("ENC 1 2 3 0001"))
    with pytest.raises(BadFrameError, match="undefined bits"):
        sc.decode_encoder_reply(sc.frame("ENC 1 2 3 8000 0"))
    with pytest.raises(BadFrameError, match="unknown fault code"):
        sc.decode_encoder_reply(sc.frame("ENC 1 2 3 0001 42"))
    with pytest.raises(BadFrameError, match="not an integer"):
        sc.decode_encoder_reply(sc.frame("ENC 1 x 3 0001 0"))
    with pytest.raises(BadFrameError, match="tag"):
        sc.decode_encoder_reply(sc.frame("@x ENC 1 2 3 0001 0"))


def test_error_replies_raise_typed_errors():
    refused = sc.encode_error(sc.ErrorCode.FAULT_LATCHED, "position command refused", FaultCode.DRIVE_FAULT, tag=8)
    assert refused == b"@8 ERR 4 1 position command refused*8269\r\n"
    with pytest.raises(DeviceFaultError, match="DRIVE_FAULT") as fault:
        sc.decode_ok_reply(refused, "POS")
    assert fault.value.code == FaultCode.DRIVE_FAULT
    with pytest.raises(LimitError, match="outside"):
        sc.decode_ok_reply(sc.encode_error(sc.ErrorCode.LIMIT, "L outside travel"), "POS")
    with pytest.raises(BadFrameError, match="garbled"):
        sc.decode_encoder_reply(sc.encode_error(sc.ErrorCode.BAD_CHECKSUM, "bad checksum"))
    with pytest.raises(LinkError, match="error 1"):
        sc.decode_encoder_reply(sc.encode_error(sc.ErrorCode.UNKNOWN_COMMAND, "what"))
    # a message with the checksum separator in it is still one valid line
    assert sc.unframe(sc.encode_error(sc.ErrorCode.LIMIT, "a*b")).startswith("ERR 3 0 a b")


def test_every_example_line_in_the_protocol_document_is_valid():
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    block = doc.split("```text\n", 1)[1].split("```", 1)[0]
    lines = [line for line in block.splitlines() if line.strip()]
    assert len(lines) >= 20
    for line in lines:
        body = sc.unframe(line.encode() + b"\r\n")  # raises if a checksum in the document is wrong
        tokens = body.split(" ")
        if tokens[0].startswith("@"):
            tokens = tokens[1:]
        if sc.REQUEST_ARITY.get(tokens[0]) == len(tokens) - 1:  # a request (replies have other arities)
            sc.decode_request(line.encode() + b"\r\n")


from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=140))
def test_random_bytes_never_decode_into_a_reading(data):
    try:
        sc.decode_encoder_reply(data)
    except (BadFrameError, LinkError, InputError):
        return
    raise AssertionError(f"{data!r} decoded as an encoder reply")


@settings(max_examples=300, deadline=None)
@given(st.integers(0, len(ENC_REPLY) - 3), st.integers(1, 255))
def test_any_corrupted_byte_of_a_real_reply_is_refused(index, flip):
    garbled = ENC_REPLY[:index] + bytes([ENC_REPLY[index] ^ flip]) + ENC_REPLY[index + 1:]
    if garbled[index:index + 1] in (b"\r", b"\n"):
        garbled = garbled[:index]  # a new line end just cuts the line short
    with pytest.raises((BadFrameError, LinkError)):
        sc.decode_encoder_reply(garbled)


def test_a_lower_case_checksum_is_refused():
    """Found by the property test above: 'b497' reads as the same number as 'B497', but the
    protocol writes upper case, so a changed byte must not pass as the same frame."""
    line = ENC_REPLY.replace(b"*B497", b"*b497")
    assert line != ENC_REPLY
    with pytest.raises(BadFrameError, match="upper-case hex"):
        sc.decode_encoder_reply(line)


# --- the cycle transaction (CYC): golden bytes -----------------------------------------------
def test_cycle_line_golden_bytes():
    assert sc.encode_request("CYC", sc.CYC_TRACK, 1_000_000, -2_000_000, 4178, -15, tag=7) == \
        b"@7 CYC 5 1000000 -2000000 4178 -15*29B2\r\n"
    assert sc.encode_request("CYC", sc.CYC_NONE, 0, 0, 0, 0, tag=65535) == b"@65535 CYC 0 0 0 0 0*833A\r\n"
    request = sc.decode_request(b"@7 CYC 5 1000000 -2000000 4178 -15*29B2\r\n")
    assert request == sc.Request("CYC", (5, 1_000_000, -2_000_000, 4178, -15), 7)
    with pytest.raises(sc.ProtocolError):
        sc.decode_request(sc.frame("CYC 5 1 2"))  # all five fields, always


def test_cycle_reply_is_the_encoder_reply_and_errors_name_the_request():
    block = sc.decode_encoder_reply(b"@7 ENC 1000000 -2000000 123456789 0003 0*85B4\r\n", "CYC")
    assert (block.l_counts, block.b_counts, block.device_time_us) == (1_000_000, -2_000_000, 123_456_789)
    with pytest.raises(LimitError, match="refused CYC"):
        sc.decode_encoder_reply(sc.encode_error(sc.ErrorCode.LIMIT, "L beyond travel", tag=7), "CYC")


def test_the_simulated_device_answers_cyc_only_with_the_capability():
    from simulator.config import config_from_dict
    from simulator.device import MountDevice
    from simulator.serial_server import answer

    device = MountDevice()
    reply = answer(device, sc.encode_request("CYC", sc.CYC_POSITION, 1000, -1000, 0, 0, tag=3))
    assert sc.reply_tag(reply) == 3 and sc.decode_encoder_reply(reply, "CYC").fault == FaultCode.NONE
    assert device.axis_l.target_deg > 0 and device.axis_b.target_deg < 0  # the command was taken
    bad = answer(device, sc.encode_request("CYC", 3, 0, 0, 0, 0, tag=4))
    with pytest.raises(LinkError, match="kind 3"):
        sc.decode_encoder_reply(bad, "CYC")
    old = MountDevice(config_from_dict({"device": {"cycle_transaction": False}}))
    with pytest.raises(LinkError, match="does not offer CYC"):
        sc.decode_encoder_reply(answer(old, sc.encode_request("CYC", 0, 0, 0, 0, 0, tag=5)), "CYC")
