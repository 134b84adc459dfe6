"""One transaction per cycle on the real links: Modbus function 23 and the CYC line.

The command cycle runs against the simulated mount over each transport, once with the cycle
transaction (the default) and once with ``exchange=off``; the device counts the requests it
receives.  With the exchange a tracking cycle is one request; without it, a read and a write.
"""

from __future__ import annotations

import asyncio

import pytest

from drivers import open_mount
from service.config import ServiceConfig
from service.control.cycle import Controller
from service.control.states import State
from simulator.config import config_from_dict
from simulator.device import MountDevice
from simulator.harness import serve_device

SITE = {"latitude_deg": 43.82, "longitude_deg": 125.28, "height_m": 250.0, "dut1_s": 0.0}


def config() -> ServiceConfig:
    return ServiceConfig.model_validate({
        "site": SITE,
        "axes": {"L": {"min_deg": -95, "max_deg": 95, "max_rate_deg_s": 5.0, "max_accel_deg_s2": 10.0},
                 "B": {"min_deg": -85, "max_deg": 85, "max_rate_deg_s": 5.0, "max_accel_deg_s2": 10.0}},
        # A patient link: this test counts requests, it does not time them.
        "link": {"timeout_s": 1.0},
        "cycle": {"rate_hz": 100.0},
        "limits": {"solar_filter": True},  # the real sky at any hour: the Sun rule has tests of its own
    })


async def cycles(ctl: Controller, n: int) -> None:
    start = ctl.metrics.cycles
    for _ in range(100 * n):
        if ctl.metrics.cycles >= start + n:
            return
        await asyncio.sleep(ctl.period_s / 2)
    raise AssertionError(f"the cycle did not run {n} cycles: {ctl.status()}")


def track_and_count(transport: str, exchange: str, device_options: dict | None = None):
    async def main():
        device = MountDevice(config_from_dict({"device": device_options or {}}))
        async with serve_device(device, transport) as link:
            mount = open_mount({"url": link.url, "exchange": exchange, "timeout_s": 1.0})
            await mount.connect()
            ctl = Controller(mount, config())
            await ctl.start()
            try:
                await ctl.slew_lb(0.5, -0.3)
                for _ in range(100):
                    if ctl.sm.state is State.TRACKING:
                        break
                    await cycles(ctl, 10)
                assert ctl.sm.state is State.TRACKING, ctl.status()
                before, n0 = dict(device.transactions), ctl.metrics.cycles
                await cycles(ctl, 100)
                after, n1 = dict(device.transactions), ctl.metrics.cycles
                used = {k: after.get(k, 0) - before.get(k, 0) for k in after if after.get(k, 0) != before.get(k, 0)}
                status = ctl.status()
            finally:
                await ctl.close()
                await mount.close()
            return used, n1 - n0, status, ctl.one_transaction
    return asyncio.run(main())


EXCHANGE_NAME = {"modbus-tcp": "fc23", "modbus-rtu": "fc23", "serial": "CYC"}


@pytest.mark.parametrize("transport", ["modbus-tcp", "modbus-rtu", "serial"])
def test_a_tracking_cycle_is_one_request(transport):
    used, n, status, one = track_and_count(transport, "auto")
    assert one and status["link"]["one_transaction"] is True
    assert status["state"] == "TRACKING" and status["link"]["errors"] == 0
    # Every request was the cycle transaction, one per cycle (give or take one in flight).
    assert set(used) == {EXCHANGE_NAME[transport]}, used
    assert n - 1 <= used[EXCHANGE_NAME[transport]] <= n + 1
    # The axes still follow their setpoint closely (the simulated drive's servo lag only).
    assert status["following_error_arcsec"] is not None and status["following_error_arcsec"] < 5.0


@pytest.mark.parametrize("transport", ["modbus-tcp", "serial"])
def test_exchange_off_and_a_drive_without_it_keep_separate_requests(transport):
    for exchange, device_options in (("off", None), ("auto", {"cycle_transaction": False})):
        used, n, status, one = track_and_count(transport, exchange, device_options)
        assert not one and status["link"]["one_transaction"] is False
        assert status["state"] == "TRACKING" and status["link"]["errors"] == 0
        assert EXCHANGE_NAME[transport] not in used
        # A read and a position write every cycle, and the heartbeat.
        assert sum(used.values()) >= 2 * n - 2, used


# --- the drivers' bytes on the wire ---------------------------------------------------------
def exchanges_on_the_wire(scheme: str, answer, read, commands) -> list[bytes]:
    """Connect the driver for ``scheme`` to a raw TCP server, make one exchange per command.

    The server answers each request with ``answer(request)`` (``read(reader)`` takes one
    request off the socket); returns every request it received, the connection's first.
    """
    received: list[bytes] = []

    async def handle(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                request = await read(reader)
                received.append(request)
                writer.write(answer(request))
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            pass
        finally:
            writer.close()

    async def main():
        server = await asyncio.start_server(handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        mount = open_mount(f"{scheme}://127.0.0.1:{port}")
        await mount.connect()
        try:
            assert mount.supports_exchange
            for command in commands:
                reading = await mount.exchange(command)
                assert reading.device_time_s == 1.0
        finally:
            await mount.close()
            server.close()
            await server.wait_closed()

    asyncio.run(main())
    return received


# 2**26 counts per turn: 45 deg is 0x00800000 counts, -22.5 deg is -0x00400000.
TRACK = dict(l_deg=45.0, b_deg=-22.5, l_deg_s=0.004178, b_deg_s=-0.000015)


def test_the_modbus_driver_sends_the_golden_function_23_request():
    from drivers import modbus_codec as mc
    from drivers.base import CycleCommand, CommandKind, DeviceInfo, StatusFlag, FaultCode
    from drivers.codec_common import EncoderBlock

    info = mc.encode_info(DeviceInfo("xymount", "SIM-XY", "1.0", 1 << 26, 1 << 26),
                          mc.CAPABILITY_CAMERA | mc.CAPABILITY_EXCHANGE)
    block = mc.encode_encoder_block(EncoderBlock(5, 6, 1_000_000, StatusFlag.READY, FaultCode.NONE, 500))

    def answer(adu: bytes) -> bytes:
        tid, unit, pdu = adu[:2], adu[6], adu[7:]
        if pdu[0] == 3:  # the device information at connect
            body = bytes([3, 2 * len(info)]) + b"".join(r.to_bytes(2, "big") for r in info)
        else:
            body = bytes([0x17, 2 * len(block)]) + b"".join(r.to_bytes(2, "big") for r in block)
        return tid + b"\0\0" + (len(body) + 1).to_bytes(2, "big") + bytes([unit]) + body

    async def read(reader):
        head = await reader.readexactly(6)
        return head + await reader.readexactly(int.from_bytes(head[4:6], "big"))

    received = exchanges_on_the_wire("modbus-tcp", answer, read, [CycleCommand(CommandKind.TRACK, **TRACK)])
    adu = received[-1]
    # MBAP: transaction id, protocol 0, length 1 + 30, unit 1; then the function-23 PDU.
    assert adu[2:7] == bytes.fromhex("0000" "001f" "01")
    assert adu[7:] == bytes.fromhex("17" "0020" "000c" "0040" "000a" "14"
                                    "00800000" "ffc00000" "00001052" "fffffff1" "0005" "0001")


def test_the_serial_driver_sends_the_golden_cyc_line():
    from drivers import serial_codec as sc
    from drivers.base import CycleCommand, CommandKind, DeviceInfo, StatusFlag, FaultCode
    from drivers.codec_common import EncoderBlock

    info = DeviceInfo("xymount", "SIM-XY", "1.0", 1 << 26, 1 << 26)
    block = EncoderBlock(5, 6, 1_000_000, StatusFlag.READY, FaultCode.NONE, 0)  # device time 1 s

    def answer(line: bytes) -> bytes:
        request = sc.decode_request(line)
        if request.verb == "INFO":
            return sc.encode_info_reply(info, 3, request.tag)
        return sc.encode_encoder_reply(block, request.tag)

    async def read(reader):
        return await reader.readuntil(b"\n")

    received = exchanges_on_the_wire("serial-tcp", answer, read, [CycleCommand(CommandKind.TRACK, **TRACK), None])
    # Tag 1 went with INFO at connect.
    assert received[1:] == [b"@2 CYC 5 8388608 -4194304 4178 -15*9D1E\r\n", sc.frame("@3 CYC 0 0 0 0 0")]
