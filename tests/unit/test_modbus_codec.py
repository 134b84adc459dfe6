"""The Modbus register map codec: golden registers, and no garbled block ever becomes an angle."""

from __future__ import annotations

import dataclasses
import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from drivers import modbus_codec as mc
from drivers.base import CameraStatus, DeviceInfo, FaultCode, StatusFlag
from drivers.codec_common import (DEFAULT_COUNTS_PER_REV, CameraBlock, EncoderBlock, b_deg_to_counts,
                                  camera_offset_from_block,
                                  counts_to_deg, crc16_modbus, deg_s_to_microdeg_s,
                                  join_int32, l_deg_to_counts, reading_from_block, split_int32)
from service.errors import BadFrameError, DeviceFaultError, InputError, LimitError

CPR = DEFAULT_COUNTS_PER_REV

GOLDEN_BLOCK = EncoderBlock(l_counts=123456, b_counts=-654321, device_time_us=10_000_000,
                            status=StatusFlag.READY | StatusFlag.IN_POSITION, fault=FaultCode.NONE,
                            watchdog_timeout_ms=1000)
# 123456 = 0x0001_E240, -654321 = 0xFFF6_040F, 10**7 us = 0x0098_9680: high word first.
GOLDEN_REGISTERS = [0x0001, 0xE240, 0xFFF6, 0x040F, 0, 0, 0x0098, 0x9680, 0x0009, 0, 1000, 1860]


def test_crc16_is_the_standard_modbus_crc():
    assert crc16_modbus(b"123456789") == 0x4B37  # the published check value of CRC-16/MODBUS
    from pymodbus.framer.rtu import FramerRTU

    # pymodbus returns the CRC in wire order (low byte first), so swap the bytes to compare.
    for data in (b"", b"\x01\x03\x00\x20\x00\x0c", bytes(range(200))):
        assert crc16_modbus(data).to_bytes(2, "little") == FramerRTU.compute_CRC(data).to_bytes(2, "big")


def test_encoder_block_golden_registers():
    assert mc.encode_encoder_block(GOLDEN_BLOCK) == GOLDEN_REGISTERS
    assert mc.decode_encoder_block(GOLDEN_REGISTERS) == GOLDEN_BLOCK


def test_encoder_block_to_degrees():
    reading = reading_from_block(mc.decode_encoder_block(GOLDEN_REGISTERS), CPR, CPR)
    assert reading.l_deg == pytest.approx(123456 * 360 / CPR, abs=1e-12)
    assert reading.b_deg == pytest.approx(-654321 * 360 / CPR, abs=1e-12)
    assert reading.device_time_s == 10.0
    assert reading.status == StatusFlag.READY | StatusFlag.IN_POSITION


def test_every_single_bit_error_is_caught():
    for index in range(len(GOLDEN_REGISTERS)):
        for bit in range(16):
            regs = list(GOLDEN_REGISTERS)
            regs[index] ^= 1 << bit
            with pytest.raises(BadFrameError):
                mc.decode_encoder_block(regs)


def test_short_and_long_blocks_are_bad_frames():
    for n in range(len(GOLDEN_REGISTERS)):
        with pytest.raises(BadFrameError, match="expected 12 registers"):
            mc.decode_encoder_block(GOLDEN_REGISTERS[:n])
    with pytest.raises(BadFrameError):
        mc.decode_encoder_block(GOLDEN_REGISTERS + [0])
    with pytest.raises(BadFrameError, match="16-bit"):
        mc.decode_encoder_block([70000] + GOLDEN_REGISTERS[1:])


def _with_crc(regs):
    regs = list(regs[:-1])
    from drivers.codec_common import registers_to_bytes
    return regs + [crc16_modbus(registers_to_bytes(regs))]


def test_valid_crc_but_impossible_content_is_still_refused():
    undefined_bit = list(GOLDEN_REGISTERS)
    undefined_bit[8] |= 1 << 14
    with pytest.raises(BadFrameError, match="undefined bits"):
        mc.decode_encoder_block(_with_crc(undefined_bit))
    unknown_fault = list(GOLDEN_REGISTERS)
    unknown_fault[9] = 99
    with pytest.raises(BadFrameError, match="unknown fault code 99"):
        mc.decode_encoder_block(_with_crc(unknown_fault))
    beyond_pole = EncoderBlock(0, CPR // 4 + 1, 0, StatusFlag.READY, FaultCode.NONE, 0)
    block = mc.decode_encoder_block(mc.encode_encoder_block(beyond_pole))
    with pytest.raises(BadFrameError, match="beyond"):
        reading_from_block(block, CPR, CPR)
    beyond_turn = EncoderBlock(CPR // 2, 0, 0, StatusFlag.READY, FaultCode.NONE, 0)
    with pytest.raises(BadFrameError, match="outside one turn"):
        reading_from_block(mc.decode_encoder_block(mc.encode_encoder_block(beyond_turn)), CPR, CPR)


def test_info_golden_and_magic():
    info = DeviceInfo("xymount", "SIM-XY", "1.0", CPR, CPR)
    regs = mc.encode_info(info)
    assert regs == [0x5859, 1, 0x0400, 0, 0x0400, 0, 0x0100, 1,
                    0x7879, 0x6D6F, 0x756E, 0x7400, 0x5349, 0x4D2D, 0x5859, 0]  # "xymount\0", "SIM-XY\0\0"
    assert mc.decode_info(regs) == (info, mc.CAPABILITY_CAMERA)
    with pytest.raises(BadFrameError, match="not an xymount-protocol device"):
        mc.decode_info([0] + regs[1:])
    with pytest.raises(BadFrameError):
        mc.decode_info(regs[:15])


def test_motion_golden_and_decode():
    request = mc.MotionRequest(mc.Command.MOVE_POSITION, l_counts=1_000_000, b_counts=-200_000)
    regs = mc.encode_motion(request)
    assert regs == [0x000F, 0x4240, 0xFFFC, 0xF2C0, 0, 0, 0, 0, 2]
    assert mc.decode_motion(regs) == request
    rate = mc.MotionRequest(mc.Command.MOVE_RATE, l_rate_microdeg_s=-15_000, b_rate_microdeg_s=2_000_000)
    assert mc.decode_motion(mc.encode_motion(rate)) == rate
    with pytest.raises(InputError, match="unknown command code 9"):
        mc.decode_motion(regs[:8] + [9])


CAMERA = CameraBlock(dx_mas=1234, dy_mas=-5678, status=CameraStatus.OK, sequence=7, l_counts=123456,
                     b_counts=-654321, device_time_us=10_000_000)


def test_camera_result_and_request():
    regs = mc.encode_camera_result(CAMERA)
    assert len(regs) == mc.CAMERA_RESULT_COUNT == 15
    assert regs[:14] == [0, 1234, 0xFFFF, 0xE9D2, 1, 7, 0x0001, 0xE240, 0xFFF6, 0x040F, 0, 0, 0x0098, 0x9680]
    assert mc.decode_camera_result(regs) == CAMERA
    offset = camera_offset_from_block(mc.decode_camera_result(regs), CPR, CPR)
    assert (offset.dx_arcsec, offset.dy_arcsec, offset.status, offset.sequence) == (1.234, -5.678, CameraStatus.OK, 7)
    assert offset.l_deg == 123456 * 360 / CPR and offset.device_time_s == 10.0
    out_block = dataclasses.replace(CAMERA, status=CameraStatus.OUT_OF_FIELD, dx_mas=0, dy_mas=0)
    out = camera_offset_from_block(mc.decode_camera_result(mc.encode_camera_result(out_block)), CPR, CPR)
    assert math.isnan(out.dx_arcsec) and not out.in_field
    for index in range(len(regs)):
        bad = list(regs)
        bad[index] ^= 0x0100
        with pytest.raises(BadFrameError):
            mc.decode_camera_result(bad)
    with pytest.raises(BadFrameError, match="expected 15"):
        mc.decode_camera_result(regs[:7])
    assert mc.decode_camera_request(mc.encode_camera_request(10_000_000, -5_000_000)[:4]) == (10_000_000, -5_000_000)


def test_angle_conversions_and_range_checks():
    assert l_deg_to_counts(180.0, CPR) == -CPR // 2  # L folds into [-180, 180)
    assert l_deg_to_counts(-190.0, CPR) == l_deg_to_counts(170.0, CPR)
    assert b_deg_to_counts(90.0, CPR) == CPR // 4
    for bad in (90.0001, -91.0, math.nan, math.inf):
        with pytest.raises(InputError):
            b_deg_to_counts(bad, CPR)
    with pytest.raises(InputError):
        l_deg_to_counts(math.nan, CPR)
    assert deg_s_to_microdeg_s(0.015) == 15_000
    with pytest.raises(InputError, match="32-bit"):
        deg_s_to_microdeg_s(5000.0)
    assert split_int32(-1) == (0xFFFF, 0xFFFF) and join_int32(0xFFFF, 0xFFFF) == -1
    with pytest.raises(InputError):
        split_int32(1 << 31)


@settings(max_examples=200, deadline=None)
@given(l_deg=st.floats(-180.0, 179.999, allow_nan=False), b_deg=st.floats(-90.0, 90.0, allow_nan=False))
def test_angles_survive_the_register_round_trip_to_half_a_count(l_deg, b_deg):
    block = EncoderBlock(l_deg_to_counts(l_deg, CPR), b_deg_to_counts(b_deg, CPR), 5, StatusFlag.READY,
                         FaultCode.NONE, 0)
    reading = reading_from_block(mc.decode_encoder_block(mc.encode_encoder_block(block)), CPR, CPR)
    half_count_deg = 0.5 * 360.0 / CPR + 1e-12
    assert abs((reading.l_deg - l_deg + 180.0) % 360.0 - 180.0) <= half_count_deg
    assert abs(reading.b_deg - b_deg) <= half_count_deg
    assert counts_to_deg(block.l_counts, CPR) == reading.l_deg


def test_exception_replies_map_to_typed_errors():
    fault = mc.exception_error(mc.EXC_DEVICE_FAILURE, "the position command", FaultCode.DRIVE_FAULT)
    assert isinstance(fault, DeviceFaultError) and fault.code == FaultCode.DRIVE_FAULT
    assert "DRIVE_FAULT" in str(fault)
    assert isinstance(mc.exception_error(mc.EXC_ILLEGAL_VALUE, "x"), LimitError)
    assert isinstance(mc.exception_error(mc.EXC_ILLEGAL_ADDRESS, "x"), BadFrameError)


def test_the_protocol_document_examples():
    from pathlib import Path

    from pymodbus.framer.rtu import FramerRTU

    doc = (Path(__file__).resolve().parents[2] / "docs" / "protocol.md").read_text()
    assert "0001 E240  FFF6 040F  0000 0000 0098 9680  0009  0000  03E8  0744" in doc
    assert " ".join(f"{r:04X}" for r in GOLDEN_REGISTERS) == "0001 E240 FFF6 040F 0000 0000 0098 9680 0009 0000 03E8 0744"
    request = bytes.fromhex("01 03 00 20 00 0C")
    assert "01 03 00 20 00 0C 44 05" in doc
    assert FramerRTU.compute_CRC(request).to_bytes(2, "big") == bytes.fromhex("44 05")
    move = mc.encode_motion(mc.MotionRequest(mc.Command.MOVE_POSITION, l_deg_to_counts(10.0, CPR),
                                             b_deg_to_counts(-6.0, CPR)))
    assert "001C 71C7  FFEE EEEF  0000 0000  0000 0000  0002" in doc
    assert move == [0x001C, 0x71C7, 0xFFEE, 0xEEEF, 0, 0, 0, 0, 2]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.integers(0, 0xFFFF), min_size=0, max_size=14))
def test_random_registers_are_refused_unless_their_crc_happens_to_match(registers):
    from drivers.codec_common import registers_to_bytes

    crc_ok = len(registers) == 12 and registers[-1] == crc16_modbus(registers_to_bytes(registers[:-1]))
    try:
        mc.decode_encoder_block(registers)
    except BadFrameError:
        assert not crc_ok or registers[8] & ~0x1FF or registers[9] > 5
        return
    assert crc_ok


# --- the cycle transaction (function 23): golden bytes -----------------------------------------
def test_cycle_transaction_write_block_and_pdu_golden_bytes():
    request = mc.MotionRequest(mc.Command.MOVE_TRACK, l_counts=1_000_000, b_counts=-2_000_000,
                               l_rate_microdeg_s=4178, b_rate_microdeg_s=-15)
    address, values = mc.encode_exchange_write(request, heartbeat=7)
    # Setpoints, command word 5 (MOVE_TRACK) and the heartbeat, from register 64.
    assert address == 64
    assert values == [0x000F, 0x4240, 0xFFE1, 0x7B80, 0x0000, 0x1052, 0xFFFF, 0xFFF1, 5, 7]
    assert mc.encode_exchange_pdu(address, values) == bytes.fromhex(
        "17" "0020" "000c" "0040" "000a" "14" "000f4240ffe17b8000001052fffffff1" "0005" "0007")
    # Without a command: the heartbeat register alone.
    assert mc.encode_exchange_write(None, heartbeat=0xBEEF) == (73, [0xBEEF])
    assert mc.encode_exchange_pdu(73, [0xBEEF]) == bytes.fromhex("17" "0020" "000c" "0049" "0001" "02" "beef")


def test_cycle_transaction_pdu_is_what_pymodbus_sends():
    from pymodbus.pdu.register_message import ReadWriteMultipleRegistersRequest

    address, values = mc.encode_exchange_write(mc.MotionRequest(mc.Command.MOVE_POSITION, 12, -34), 99)
    pdu = ReadWriteMultipleRegistersRequest(read_address=mc.ENCODER_ADDRESS, read_count=mc.ENCODER_COUNT,
                                            write_address=address, write_registers=values)
    assert bytes([pdu.function_code]) + pdu.encode() == mc.encode_exchange_pdu(address, values)


def test_cycle_transaction_reply_golden_bytes():
    block = EncoderBlock(1_000_000, -2_000_000, 123_456_789, StatusFlag.READY | StatusFlag.MOVING_L,
                         FaultCode.NONE, 500)
    reply = bytes.fromhex("17" "18" "000f4240" "ffe17b80" "00000000075bcd15" "0003" "0000" "01f4" "11cf")
    assert mc.decode_exchange_reply_pdu(reply) == block
    with pytest.raises(BadFrameError, match="CRC"):
        mc.decode_exchange_reply_pdu(reply[:-1] + b"\xce")
    with pytest.raises(BadFrameError, match="carries"):
        mc.decode_exchange_reply_pdu(reply[:-2])
    with pytest.raises(LimitError):  # exception 3: the command was outside the limits
        mc.decode_exchange_reply_pdu(bytes.fromhex("9703"))


def test_cycle_transaction_refuses_what_does_not_fit():
    with pytest.raises(InputError):
        mc.encode_exchange_write(None, heartbeat=0x10000)
    with pytest.raises(InputError):
        mc.encode_exchange_pdu(64, [])
    with pytest.raises(InputError):
        mc.encode_exchange_pdu(64, [0x10000])
