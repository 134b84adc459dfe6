"""The Modbus transport: :class:`ModbusMount` speaks the xymount register map over TCP or RTU.

A thin async shell around :mod:`drivers.modbus_codec` and pymodbus's async clients.  pymodbus's
own retries and automatic reconnection are switched off (``retries=0, reconnect_delay=0``) so
that :mod:`drivers.link` alone decides: each transaction has a timeout, link errors are retried
with backoff, a timed-out connection is closed and reopened, and every failure surfaces as one
of the project's typed errors (LinkDownError, LinkTimeoutError, BadFrameError,
DeviceFaultError).  Modbus exception replies become errors too; nothing is returned unchecked.
"""

from __future__ import annotations

import asyncio
import math

from pymodbus.client import AsyncModbusSerialClient, AsyncModbusTcpClient
from pymodbus.exceptions import ConnectionException, ModbusException, ModbusIOException
from pymodbus.framer import FramerType

from drivers import modbus_codec as mc
from drivers.base import (CameraOffset, CommandKind, CycleCommand, CycleExchange, DeviceInfo, DeviceStatus,
                          EncoderReading, FaultCode, Mount, StarCamera)
from drivers.codec_common import (b_deg_to_counts, camera_offset_from_block, deg_s_to_microdeg_s,
                                  deg_to_microdeg, l_deg_to_counts, reading_from_block,
                                  trusted_reading)
from drivers.link import LinkPolicy, with_retries
from service.errors import (BadFrameError, DeviceFaultError, LinkDownError, LinkError,
                            LinkTimeoutError)

CAMERA_POLLS = 20  # result reads before a camera exposure counts as lost


class ModbusMount(Mount, StarCamera, CycleExchange):
    """A mount behind a Modbus TCP or RTU link (implements :class:`drivers.base.Mount`).

    ``exchange=False`` keeps the cycle to separate read and write requests even when the device
    offers the one-transaction cycle (function 23).
    """

    def __init__(self, *, host: str | None = None, port: int = 502, serial_port: str | None = None,
                 baudrate: int = 115200, device_id: int = mc.DEVICE_ID,
                 policy: LinkPolicy | None = None, exchange: bool = True) -> None:
        if (host is None) == (serial_port is None):
            raise ValueError("give exactly one of host (Modbus TCP) or serial_port (Modbus RTU)")
        self.host, self.port = host, int(port)
        self.serial_port, self.baudrate = serial_port, int(baudrate)
        self.device_id = int(device_id)
        self.policy = policy or LinkPolicy()
        self._client: AsyncModbusTcpClient | AsyncModbusSerialClient | None = None
        self._info: DeviceInfo | None = None
        self.capabilities = 0
        self._heartbeat_counter = 0
        self._last_device_time_s = -1.0
        self._lock = asyncio.Lock()
        self.exchange_allowed = bool(exchange)

    @property
    def supports_exchange(self) -> bool:
        """True when connected to a device that offers function 23, and not switched off."""
        return self.exchange_allowed and bool(self.capabilities & mc.CAPABILITY_EXCHANGE)

    @property
    def describe(self) -> str:
        if self.host is not None:
            return f"Modbus TCP device {self.host}:{self.port} (unit {self.device_id})"
        return f"Modbus RTU device on {self.serial_port} (unit {self.device_id})"

    def __repr__(self) -> str:
        return f"ModbusMount({self.describe})"

    # --- connection -------------------------------------------------------------------------
    async def connect(self) -> None:
        async with self._lock:
            await with_retries(self.policy, self._open, self._drop)
            try:
                self._info, self.capabilities = await with_retries(self.policy, self._read_info, self._drop)
            except BadFrameError as exc:
                raise BadFrameError(f"the {self.describe} does not answer with the xymount register map "
                                    f"(is it the right device?): {exc}") from exc

    async def close(self) -> None:
        await self._drop(None)

    async def __aenter__(self) -> "ModbusMount":
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _open(self) -> None:
        if self._client is not None and self._client.connected:
            return
        await self._drop(None)
        # pymodbus has one timeout for connecting and for each reply: connect with the connect
        # timeout; _attempt sets the reply timeout before each request (pymodbus reads it there).
        connect_s = self.policy.connect_timeout_s
        if self.host is not None:
            client = AsyncModbusTcpClient(self.host, port=self.port, timeout=connect_s, retries=0, reconnect_delay=0)
        else:
            client = AsyncModbusSerialClient(self.serial_port, framer=FramerType.RTU, baudrate=self.baudrate,
                                             timeout=connect_s, retries=0, reconnect_delay=0)
        try:
            ok = await asyncio.wait_for(client.connect(), self.policy.connect_timeout_s + 0.5)
        except (asyncio.TimeoutError, OSError) as exc:
            client.close()
            raise LinkDownError(f"cannot connect to the {self.describe}: {exc or 'timed out'}") from exc
        if not ok:
            client.close()
            raise LinkDownError(f"cannot connect to the {self.describe}: connection refused or port absent")
        port = getattr(client.ctx.transport, "sync_serial", None)
        if port is not None:
            # RTU has no transaction id: bytes that arrived before we were ready must not pass
            # for a reply (pyserial flushes on open; this covers the moments since).
            port.reset_input_buffer()
        self._client = client

    async def _drop(self, _error: LinkError | None) -> None:
        # A new connection may reach a restarted device whose clock began again.
        self._last_device_time_s = -1.0
        client, self._client = self._client, None
        if client is not None:
            client.close()

    # --- transactions ----------------------------------------------------------------------
    async def _attempt(self, what: str, call, decode=None):
        """One request and its reply, no retry: ``call(client)`` returns the pymodbus reply.

        Returns ``decode(registers)`` (or the reply); raises the project's typed errors.
        """
        await self._open()
        client = self._client
        assert client is not None
        client.ctx.comm_params.timeout_connect = self.policy.timeout_s  # see _open; policy may change
        try:
            # pymodbus times the reply itself; this bound only guards against a hang inside it.
            async with asyncio.timeout(self.policy.timeout_s * 2 + 0.5):
                reply = await call(client)
        except ConnectionException as exc:
            raise LinkDownError(f"{what}: the link to the {self.describe} is down ({exc})") from exc
        except ModbusIOException as exc:
            if not client.connected:
                raise LinkDownError(f"{what}: the link to the {self.describe} was lost") from exc
            raise LinkTimeoutError(f"{what}: no reply from the {self.describe} within "
                                   f"{self.policy.timeout_s:g} s") from exc
        except asyncio.TimeoutError as exc:
            raise LinkTimeoutError(f"{what}: no reply from the {self.describe} within "
                                   f"{self.policy.timeout_s:g} s") from exc
        except ModbusException as exc:
            raise BadFrameError(f"{what}: malformed reply from the {self.describe}: {exc}") from exc
        if reply.isError():
            code = getattr(reply, "exception_code", 0)
            fault = await self._fault_for_refusal() if code == mc.EXC_DEVICE_FAILURE else FaultCode.NONE
            raise mc.exception_error(code, what, fault)
        return decode(reply.registers) if decode is not None else reply

    async def _transact(self, what: str, call, decode=None):
        """A request through the retry policy, under the link lock (one transaction at a time)."""
        async with self._lock:
            return await with_retries(self.policy, lambda: self._attempt(what, call, decode), self._after_error)

    async def _after_error(self, error: LinkError) -> None:
        # Modbus TCP numbers its transactions: a late reply to a timed-out request carries an old
        # transaction id and is skipped, so the connection can stay (reopening it costs a
        # connect, i.e. more cycles without a reading).  RTU has no id: drop and reopen.
        if self.host is not None and isinstance(error, LinkTimeoutError):
            return
        await self._drop(error)

    async def _fault_for_refusal(self) -> FaultCode:
        """The latched fault, read once (best effort) to name it in the refusal's message."""
        try:
            reply = await self._client.read_holding_registers(mc.ENCODER_ADDRESS, count=mc.ENCODER_COUNT,
                                                              device_id=self.device_id)
            return mc.decode_encoder_block(reply.registers).fault
        except (ModbusException, LinkError, AttributeError):
            return FaultCode.NONE

    async def _read(self, address: int, count: int, what: str, decode):
        return await self._transact(what, lambda c: c.read_holding_registers(
            address, count=count, device_id=self.device_id), decode)

    async def _write(self, address: int, values: list[int], what: str) -> None:
        if len(values) == 1:
            await self._transact(what, lambda c: c.write_register(address, values[0], device_id=self.device_id))
        else:
            await self._transact(what, lambda c: c.write_registers(address, values, device_id=self.device_id))

    async def _read_info(self):
        info, caps = await self._attempt("reading the device information", lambda c: c.read_holding_registers(
            mc.INFO_ADDRESS, count=mc.INFO_COUNT, device_id=self.device_id), mc.decode_info)
        if info.protocol_version != mc.PROTOCOL_VERSION:
            raise LinkError(f"the {self.describe} speaks register-map version {info.protocol_version}; "
                            f"this driver knows version {mc.PROTOCOL_VERSION}")
        return info, caps

    def _scales(self) -> tuple[int, int]:
        if self._info is None:
            raise LinkDownError(f"the {self.describe} is not connected: call connect() first")
        return self._info.counts_per_rev_l, self._info.counts_per_rev_b

    # --- the Mount protocol ---------------------------------------------------------------------
    async def info(self) -> DeviceInfo:
        if self._info is None:
            raise LinkDownError(f"the {self.describe} is not connected: call connect() first")
        return self._info

    async def read_encoders(self) -> EncoderReading:
        cpr_l, cpr_b = self._scales()
        reading = await self._read(mc.ENCODER_ADDRESS, mc.ENCODER_COUNT, "reading the encoders",
                                   lambda regs: self._fresh(reading_from_block(mc.decode_encoder_block(regs),
                                                                               cpr_l, cpr_b)))
        return trusted_reading(reading, self.describe)

    def _fresh(self, reading: EncoderReading) -> EncoderReading:
        """Refuse a reading older than the last one: a late reply to an earlier request (RTU)."""
        if reading.device_time_s < self._last_device_time_s:
            raise BadFrameError(f"the {self.describe} answered with a reading from device time "
                                f"{reading.device_time_s:.6f} s, older than the previous "
                                f"{self._last_device_time_s:.6f} s (a late reply)")
        self._last_device_time_s = reading.device_time_s
        return reading

    async def read_status(self) -> DeviceStatus:
        block = await self._read(mc.ENCODER_ADDRESS, mc.ENCODER_COUNT, "reading the status",
                                 mc.decode_encoder_block)
        return DeviceStatus(status=block.status, fault=block.fault,
                            device_time_s=block.device_time_us / 1e6,
                            heartbeat_timeout_s=block.watchdog_timeout_ms / 1000.0,
                            extra={"transport": "modbus-tcp" if self.host is not None else "modbus-rtu"})

    def _motion(self, kind: CommandKind, l_deg: float = 0.0, b_deg: float = 0.0, l_deg_s: float = 0.0,
                b_deg_s: float = 0.0) -> mc.MotionRequest:
        cpr_l, cpr_b = self._scales()
        if kind is CommandKind.POSITION:
            return mc.MotionRequest(mc.Command.MOVE_POSITION, l_counts=l_deg_to_counts(l_deg, cpr_l),
                                    b_counts=b_deg_to_counts(b_deg, cpr_b))
        if kind is CommandKind.TRACK:
            return mc.MotionRequest(mc.Command.MOVE_TRACK, l_counts=l_deg_to_counts(l_deg, cpr_l),
                                    b_counts=b_deg_to_counts(b_deg, cpr_b),
                                    l_rate_microdeg_s=deg_s_to_microdeg_s(l_deg_s, "L rate"),
                                    b_rate_microdeg_s=deg_s_to_microdeg_s(b_deg_s, "B rate"))
        raise ValueError(f"no motion request for {kind!r}")

    async def command_position(self, l_deg: float, b_deg: float) -> None:
        request = self._motion(CommandKind.POSITION, l_deg, b_deg)
        await self._write(mc.MOTION_ADDRESS, mc.encode_motion(request), "the position command")

    async def command_rate(self, l_deg_s: float, b_deg_s: float) -> None:
        self._scales()
        request = mc.MotionRequest(mc.Command.MOVE_RATE,
                                   l_rate_microdeg_s=deg_s_to_microdeg_s(l_deg_s, "L rate"),
                                   b_rate_microdeg_s=deg_s_to_microdeg_s(b_deg_s, "B rate"))
        await self._write(mc.MOTION_ADDRESS, mc.encode_motion(request), "the rate command")

    async def command_track(self, l_deg: float, b_deg: float, l_deg_s: float, b_deg_s: float) -> None:
        request = self._motion(CommandKind.TRACK, l_deg, b_deg, l_deg_s, b_deg_s)
        await self._write(mc.MOTION_ADDRESS, mc.encode_motion(request), "the trajectory command")

    async def exchange(self, command: CycleCommand | None) -> EncoderReading:
        """The whole cycle in one function-23 request: command and heartbeat in, encoders out."""
        if not self.supports_exchange:
            raise LinkError(f"the {self.describe} does not offer the one-transaction cycle (function 23)")
        cpr_l, cpr_b = self._scales()
        request = None
        if command is not None and command.kind is not CommandKind.NONE:
            request = self._motion(command.kind, command.l_deg, command.b_deg, command.l_deg_s, command.b_deg_s)
        self._heartbeat_counter = (self._heartbeat_counter + 1) & 0xFFFF
        address, values = mc.encode_exchange_write(request, self._heartbeat_counter)
        reading = await self._transact(
            "the cycle transaction",
            lambda c: c.readwrite_registers(read_address=mc.ENCODER_ADDRESS, read_count=mc.ENCODER_COUNT,
                                            write_address=address, values=values, device_id=self.device_id),
            lambda regs: self._fresh(reading_from_block(mc.decode_encoder_block(regs), cpr_l, cpr_b)))
        return trusted_reading(reading, self.describe)

    async def stop(self) -> None:
        await self._write(mc.COMMAND_ADDRESS, [int(mc.Command.STOP)], "the stop command")

    async def reset_fault(self) -> None:
        await self._write(mc.COMMAND_ADDRESS, [int(mc.Command.RESET_FAULT)], "the fault reset")

    async def heartbeat(self) -> None:
        self._heartbeat_counter = (self._heartbeat_counter + 1) & 0xFFFF
        await self._write(mc.HEARTBEAT_ADDRESS, [self._heartbeat_counter], "the heartbeat")

    async def set_watchdog_timeout(self, timeout_s: float) -> None:
        """Set the device's heartbeat timeout (0 switches the watchdog off)."""
        if not math.isfinite(timeout_s) or not 0.0 <= timeout_s <= 65.535:
            raise ValueError(f"watchdog timeout must be within [0, 65.535] s, got {timeout_s!r}")
        await self._write(mc.WATCHDOG_TIMEOUT_ADDRESS, [round(timeout_s * 1000)], "the watchdog setting")

    # --- star camera -----------------------------------------------------------------------------
    async def camera_offset(self, star_l_deg: float, star_b_deg: float) -> CameraOffset:
        """Expose the device's star camera on a star at true (L, B); see drivers.base.StarCamera."""
        if not self.capabilities & mc.CAPABILITY_CAMERA:
            raise DeviceFaultError(f"the {self.describe} has no star camera")
        cpr_l, cpr_b = self._scales()
        before = await self._read(mc.CAMERA_RESULT_ADDRESS, mc.CAMERA_RESULT_COUNT, "reading the camera",
                                  mc.decode_camera_result)
        request = mc.encode_camera_request(deg_to_microdeg(star_l_deg, "star L"),
                                           deg_to_microdeg(star_b_deg, "star B"))
        await self._write(mc.CAMERA_REQUEST_ADDRESS, request, "the camera exposure")
        for _ in range(CAMERA_POLLS):
            block = await self._read(mc.CAMERA_RESULT_ADDRESS, mc.CAMERA_RESULT_COUNT, "reading the camera",
                                     mc.decode_camera_result)
            if block.sequence != before.sequence:
                return camera_offset_from_block(block, cpr_l, cpr_b)
            await asyncio.sleep(self.policy.backoff_initial_s)
        raise LinkTimeoutError(f"the {self.describe} took no camera exposure")
