"""The ASCII transport: :class:`SerialMount` speaks the xymount line protocol.

Over a serial port (pyserial through ``serial_asyncio_fast``; a pty works the same) or over a
TCP socket to a serial-to-Ethernet converter.  A thin async shell around
:mod:`drivers.serial_codec`: every request carries a transaction tag and the reply must carry
the same one, so a late reply to an earlier request is skipped, never mistaken for the answer.
Timeouts, retries with backoff and reopening of a lost port follow :mod:`drivers.link`.
"""

from __future__ import annotations

import asyncio
import math

import serial as pyserial
import serial_asyncio_fast

from drivers import serial_codec as sc
from drivers.base import (CAPABILITY_EXCHANGE, CameraOffset, CommandKind, CycleCommand, CycleExchange, DeviceInfo,
                          DeviceStatus, EncoderReading, Mount, StarCamera)
from drivers.codec_common import (b_deg_to_counts, camera_offset_from_block, deg_s_to_microdeg_s,
                                  deg_to_microdeg, l_deg_to_counts, reading_from_block, trusted_reading)
from drivers.link import LinkPolicy, with_retries
from service.errors import BadFrameError, LinkDownError, LinkError, LinkTimeoutError


class SerialMount(Mount, StarCamera, CycleExchange):
    """A mount behind the ASCII line protocol (implements :class:`drivers.base.Mount`).

    Give ``port`` (a serial device path such as ``/dev/ttyUSB0`` or ``/dev/pts/3``) or ``host``
    and ``tcp_port`` (a serial-over-TCP converter).  ``exchange=False`` keeps the cycle to
    separate ``ENC`` and command lines even when the device offers ``CYC``.
    """

    def __init__(self, port: str | None = None, *, baudrate: int = 115200, host: str | None = None,
                 tcp_port: int | None = None, policy: LinkPolicy | None = None, exchange: bool = True) -> None:
        if (port is None) == (host is None):
            raise ValueError("give exactly one of port (serial device) or host (serial over TCP)")
        if host is not None and tcp_port is None:
            raise ValueError("serial over TCP needs tcp_port")
        self.port, self.baudrate = port, int(baudrate)
        self.host, self.tcp_port = host, tcp_port
        self.policy = policy or LinkPolicy()
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._info: DeviceInfo | None = None
        self.capabilities = 0
        self._tag = 0
        self._lock = asyncio.Lock()
        self.stale_replies_skipped = 0
        self.exchange_allowed = bool(exchange)

    @property
    def supports_exchange(self) -> bool:
        """True when connected to a device that offers the ``CYC`` line, and not switched off."""
        return self.exchange_allowed and bool(self.capabilities & CAPABILITY_EXCHANGE)

    @property
    def describe(self) -> str:
        if self.host is not None:
            return f"serial-protocol device at {self.host}:{self.tcp_port}"
        return f"serial-protocol device on {self.port}"

    def __repr__(self) -> str:
        return f"SerialMount({self.describe})"

    # --- connection -------------------------------------------------------------------------
    async def connect(self) -> None:
        async with self._lock:
            await with_retries(self.policy, self._open, self._on_link_error)
            try:
                self._info, self.capabilities = await with_retries(
                    self.policy, lambda: self._attempt("INFO", (), sc.decode_info_reply), self._on_link_error)
            except BadFrameError as exc:
                raise BadFrameError(f"the {self.describe} does not answer in the xymount line protocol "
                                    f"(is it the right port and device?): {exc}") from exc

    async def close(self) -> None:
        await self._drop()

    async def __aenter__(self) -> "SerialMount":
        await self.connect()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.close()

    async def _open(self) -> None:
        if self._writer is not None and not self._writer.is_closing():
            return
        await self._drop()
        try:
            if self.host is not None:
                opening = asyncio.open_connection(self.host, self.tcp_port)
            else:
                opening = serial_asyncio_fast.open_serial_connection(url=self.port, baudrate=self.baudrate)
            reader, writer = await asyncio.wait_for(opening, self.policy.connect_timeout_s)
        except asyncio.TimeoutError as exc:
            raise LinkDownError(f"cannot open the {self.describe}: timed out") from exc
        except (OSError, pyserial.SerialException) as exc:
            raise LinkDownError(f"cannot open the {self.describe}: {exc}") from exc
        serial_instance = getattr(writer.transport, "serial", None)
        if serial_instance is not None:
            serial_instance.reset_input_buffer()  # bytes left from before are not replies to us
        self._reader, self._writer = reader, writer

    async def _drop(self) -> None:
        writer, self._writer, self._reader = self._writer, None, None
        if writer is not None:
            writer.close()
            try:
                await asyncio.wait_for(writer.wait_closed(), 1.0)
            except (OSError, asyncio.TimeoutError, pyserial.SerialException):
                pass

    async def _on_link_error(self, error: LinkError) -> None:
        # A dead port must be reopened; after a timeout or a garbled line the tags are enough.
        if isinstance(error, LinkDownError):
            await self._drop()

    # --- transactions ----------------------------------------------------------------------
    async def _attempt(self, verb: str, args: tuple[int, ...], decode):
        await self._open()
        reader, writer = self._reader, self._writer
        assert reader is not None and writer is not None
        self._tag = (self._tag + 1) % (sc.MAX_TAG + 1)
        tag = self._tag
        try:
            writer.write(sc.encode_request(verb, *args, tag=tag))
            await writer.drain()
        except (OSError, pyserial.SerialException) as exc:
            raise LinkDownError(f"{verb}: cannot write to the {self.describe}: {exc}") from exc
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.policy.timeout_s
        while True:
            remaining = deadline - loop.time()
            if remaining <= 0:
                raise LinkTimeoutError(f"{verb}: no reply from the {self.describe} within {self.policy.timeout_s:g} s")
            try:
                async with asyncio.timeout(remaining):
                    line = await reader.readuntil(b"\n")
            except TimeoutError as exc:
                raise LinkTimeoutError(f"{verb}: no reply from the {self.describe} within "
                                       f"{self.policy.timeout_s:g} s") from exc
            except asyncio.IncompleteReadError as exc:
                raise LinkDownError(f"{verb}: the {self.describe} closed the link") from exc
            except asyncio.LimitOverrunError as exc:
                await reader.read(exc.consumed)
                raise BadFrameError(f"{verb}: the {self.describe} sent an over-long line") from exc
            except (OSError, pyserial.SerialException) as exc:
                raise LinkDownError(f"{verb}: reading from the {self.describe} failed: {exc}") from exc
            if sc.reply_tag(line) != tag:
                self.stale_replies_skipped += 1  # a late reply to an earlier request
                continue
            return decode(line)

    async def _transact(self, verb: str, args: tuple[int, ...], decode):
        async with self._lock:
            return await with_retries(self.policy, lambda: self._attempt(verb, args, decode),
                                      self._on_link_error)

    def _scales(self) -> tuple[int, int]:
        if self._info is None:
            raise LinkDownError(f"the {self.describe} is not connected: call connect() first")
        return self._info.counts_per_rev_l, self._info.counts_per_rev_b

    @staticmethod
    def _ok(verb: str):
        return lambda line: sc.decode_ok_reply(line, verb)

    # --- the Mount protocol ---------------------------------------------------------------------
    async def info(self) -> DeviceInfo:
        if self._info is None:
            raise LinkDownError(f"the {self.describe} is not connected: call connect() first")
        return self._info

    async def read_encoders(self) -> EncoderReading:
        cpr_l, cpr_b = self._scales()
        reading = await self._transact(
            "ENC", (), lambda line: reading_from_block(sc.decode_encoder_reply(line), cpr_l, cpr_b))
        return trusted_reading(reading, self.describe)

    async def exchange(self, command: CycleCommand | None) -> EncoderReading:
        """The whole cycle on one ``CYC`` line: command and heartbeat in, encoders out."""
        if not self.supports_exchange:
            raise LinkError(f"the {self.describe} does not offer the one-line cycle (CYC)")
        cpr_l, cpr_b = self._scales()
        args: tuple[int, ...] = (sc.CYC_NONE, 0, 0, 0, 0)
        if command is not None and command.kind is CommandKind.POSITION:
            args = (sc.CYC_POSITION, l_deg_to_counts(command.l_deg, cpr_l), b_deg_to_counts(command.b_deg, cpr_b), 0, 0)
        elif command is not None and command.kind is CommandKind.TRACK:
            args = (sc.CYC_TRACK, l_deg_to_counts(command.l_deg, cpr_l), b_deg_to_counts(command.b_deg, cpr_b),
                    deg_s_to_microdeg_s(command.l_deg_s, "L rate"), deg_s_to_microdeg_s(command.b_deg_s, "B rate"))
        reading = await self._transact(
            "CYC", args, lambda line: reading_from_block(sc.decode_encoder_reply(line, "CYC"), cpr_l, cpr_b))
        return trusted_reading(reading, self.describe)

    async def read_status(self) -> DeviceStatus:
        block = await self._transact("STAT", (), sc.decode_status_reply)
        return DeviceStatus(status=block.status, fault=block.fault,
                            device_time_s=block.device_time_us / 1e6,
                            heartbeat_timeout_s=block.watchdog_timeout_ms / 1000.0,
                            extra={"transport": "serial-tcp" if self.host is not None else "serial"})

    async def command_position(self, l_deg: float, b_deg: float) -> None:
        cpr_l, cpr_b = self._scales()
        args = (l_deg_to_counts(l_deg, cpr_l), b_deg_to_counts(b_deg, cpr_b))
        await self._transact("POS", args, self._ok("POS"))

    async def command_rate(self, l_deg_s: float, b_deg_s: float) -> None:
        self._scales()
        args = (deg_s_to_microdeg_s(l_deg_s, "L rate"), deg_s_to_microdeg_s(b_deg_s, "B rate"))
        await self._transact("RATE", args, self._ok("RATE"))

    async def command_track(self, l_deg: float, b_deg: float, l_deg_s: float, b_deg_s: float) -> None:
        cpr_l, cpr_b = self._scales()
        args = (l_deg_to_counts(l_deg, cpr_l), b_deg_to_counts(b_deg, cpr_b),
                deg_s_to_microdeg_s(l_deg_s, "L rate"), deg_s_to_microdeg_s(b_deg_s, "B rate"))
        await self._transact("TRK", args, self._ok("TRK"))

    async def stop(self) -> None:
        await self._transact("STOP", (), self._ok("STOP"))

    async def reset_fault(self) -> None:
        await self._transact("RST", (), self._ok("RST"))

    async def heartbeat(self) -> None:
        await self._transact("HB", (), self._ok("HB"))

    async def set_watchdog_timeout(self, timeout_s: float) -> None:
        """Set the device's heartbeat timeout (0 switches the watchdog off)."""
        if not math.isfinite(timeout_s) or not 0.0 <= timeout_s <= 65.535:
            raise ValueError(f"watchdog timeout must be within [0, 65.535] s, got {timeout_s!r}")
        await self._transact("WDT", (round(timeout_s * 1000),), self._ok("WDT"))

    async def camera_offset(self, star_l_deg: float, star_b_deg: float) -> CameraOffset:
        """Expose the device's star camera on a star at true (L, B); see drivers.base.StarCamera."""
        cpr_l, cpr_b = self._scales()
        args = (deg_to_microdeg(star_l_deg, "star L"), deg_to_microdeg(star_b_deg, "star B"))
        return await self._transact(
            "CAM", args, lambda line: camera_offset_from_block(sc.decode_camera_reply(line), cpr_l, cpr_b))
