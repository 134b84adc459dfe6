"""ASCII line-protocol servers for the simulated mount: on a pty, or on a TCP socket.

:func:`answer` turns one request line into one reply line with :mod:`drivers.serial_codec`
and one call into :class:`~simulator.device.MountDevice`; the two servers only move bytes.

* :class:`PtySerialServer` opens a pseudo-terminal, serves on its master side and publishes
  the slave path (``/dev/pts/N``) for the controller to open as a serial port;
* :class:`TcpSerialServer` serves the same lines on a TCP port (a serial-over-Ethernet
  converter), ``port=0`` letting the OS choose.

Link faults: ``reply_delay_s`` holds a reply back, ``corrupt_probability`` garbles a
character of it (its checksum then fails), and ``drop_link`` makes the pty silent (input is
discarded, like a cut cable) or closes the TCP connections and the listener until it clears.
"""

from __future__ import annotations

import asyncio
import os
import tty

from drivers import serial_codec as sc
from drivers.base import CAPABILITY_EXCHANGE, FaultCode
from service.errors import BadFrameError, ConfigError, DeviceFaultError, LimitError
from simulator.link_drop import DropLinkMixin
from simulator.device import MountDevice


def answer(device: MountDevice, line: bytes) -> bytes:
    """The device's reply to one request line (always exactly one line)."""
    try:
        request = sc.decode_request(line)
    except BadFrameError as exc:
        return sc.encode_error(sc.ErrorCode.BAD_CHECKSUM, str(exc)[:60])
    except sc.ProtocolError as exc:
        return sc.encode_error(exc.code, str(exc))
    tag, verb, args = request.tag, request.verb, request.args
    device.transactions[verb] += 1
    try:
        if verb == "ENC":
            return sc.encode_encoder_reply(device.encoder_block(), tag)
        if verb == "STAT":
            return sc.encode_status_reply(device.encoder_block(), tag)
        if verb == "INFO":
            return sc.encode_info_reply(device.info, device.capabilities, tag)
        if verb == "CYC":
            return _cycle(device, args, tag)
        if verb == "POS":
            device.command_position_counts(*args)
        elif verb == "TRK":
            device.command_track_counts(args[0], args[1], args[2] / 1e6, args[3] / 1e6)
        elif verb == "RATE":
            device.command_rate(args[0] / 1e6, args[1] / 1e6)
        elif verb == "STOP":
            device.stop()
        elif verb == "RST":
            device.reset_fault()
        elif verb == "HB":
            device.heartbeat()
        elif verb == "WDT":
            device.set_watchdog_timeout_s(args[0] / 1000.0)
        elif verb == "CAM":
            device.heartbeat()
            return sc.encode_camera_reply(device.camera_offset(args[0] / 1e6, args[1] / 1e6).block(), tag)
        return sc.encode_ok(verb, tag)
    except LimitError as exc:
        return sc.encode_error(sc.ErrorCode.LIMIT, str(exc), tag=tag)
    except DeviceFaultError as exc:
        return sc.encode_error(sc.ErrorCode.FAULT_LATCHED, str(exc), FaultCode(exc.code), tag=tag)


def _cycle(device: MountDevice, args: tuple[int, ...], tag: int | None) -> bytes:
    """``CYC kind l b l_rate b_rate``: the command, the heartbeat, then the encoders latched after them."""
    if not device.capabilities & CAPABILITY_EXCHANGE:
        return sc.encode_error(sc.ErrorCode.UNKNOWN_COMMAND, "this device does not offer CYC", tag=tag)
    kind = args[0]
    if kind == sc.CYC_POSITION:
        device.command_position_counts(args[1], args[2])
    elif kind == sc.CYC_TRACK:
        device.command_track_counts(args[1], args[2], args[3] / 1e6, args[4] / 1e6)
    elif kind == sc.CYC_NONE:
        device.heartbeat()
    else:
        return sc.encode_error(sc.ErrorCode.BAD_ARGUMENT, f"CYC kind {kind} is not 0, 2 or 5", tag=tag)
    return sc.encode_encoder_reply(device.encoder_block(), tag)


def garble(reply: bytes) -> bytes:
    """The reply with one character of its body changed (its checksum no longer matches)."""
    i = min(2, len(reply) - 3)
    return reply[:i] + bytes([reply[i] ^ 0x01]) + reply[i + 1:]


class _LineServer:
    """Shared request handling: one line in, faults applied, one line out (in order)."""

    def __init__(self, device: MountDevice) -> None:
        self.device = device
        self.in_flight = 0  # requests received and not yet answered (or dropped)
        self._quiet = asyncio.Event()
        self._quiet.set()

    def _begin(self) -> None:
        self.in_flight += 1
        self._quiet.clear()

    def _end(self) -> None:
        self.in_flight -= 1
        if not self.in_flight:
            self._quiet.set()

    async def quiet(self) -> None:
        """Wait until every request received so far has been answered (or dropped)."""
        await self._quiet.wait()

    async def reply_for(self, line: bytes) -> bytes | None:
        faults = self.device.faults
        if faults.drop_link:
            return None
        if faults.reply_delay_s > 0:
            await asyncio.sleep(faults.reply_delay_s)
        reply = answer(self.device, line)
        if self.device.corrupt_this_reply():
            reply = garble(reply)
        return reply


def _split_lines(buffer: bytearray) -> list[bytes]:
    lines = []
    while True:
        end = buffer.find(b"\n")
        if end < 0:
            if len(buffer) > sc.MAX_LINE_BYTES:
                buffer.clear()  # line noise without an end: drop it, as a UART would overflow
            return lines
        lines.append(bytes(buffer[:end + 1]))
        del buffer[:end + 1]


class PtySerialServer(_LineServer):
    """The ASCII protocol on the master side of a new pty; the controller opens :attr:`path`."""

    def __init__(self, device: MountDevice) -> None:
        super().__init__(device)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)  # no echo or line editing on the controller's side
        os.set_blocking(self._master, False)
        self.path = os.ttyname(self._slave)
        self._buffer = bytearray()
        self._queue: asyncio.Queue[bytes] = asyncio.Queue()
        self._worker: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> "PtySerialServer":
        self._loop = asyncio.get_running_loop()
        self._loop.add_reader(self._master, self._on_readable)
        self._worker = self._loop.create_task(self._serve())
        return self

    def _on_readable(self) -> None:
        try:
            data = os.read(self._master, 4096)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return  # EIO while no one holds the slave open
        if self.device.faults.drop_link:
            return
        self._buffer.extend(data)
        for line in _split_lines(self._buffer):
            self._begin()
            self._queue.put_nowait(line)

    async def _serve(self) -> None:
        while True:
            line = await self._queue.get()
            try:
                reply = await self.reply_for(line)
                if reply is not None and not self.device.faults.drop_link:
                    try:
                        os.write(self._master, reply)
                    except OSError:
                        pass  # the controller closed the port; the reply is lost as on a real line
            finally:
                self._end()

    async def stop(self) -> None:
        if self._worker is not None:
            self._worker.cancel()
            try:
                await self._worker
            except asyncio.CancelledError:
                pass
            self._worker = None
        if self._loop is not None:
            self._loop.remove_reader(self._master)
            self._loop = None
        for fd in (self._master, self._slave):
            try:
                os.close(fd)
            except OSError:
                pass

    async def __aenter__(self) -> "PtySerialServer":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()


class TcpSerialServer(DropLinkMixin, _LineServer):
    """The ASCII protocol on a TCP port (one line per request, any number of clients)."""

    def __init__(self, device: MountDevice, host: str = "127.0.0.1", port: int = 0) -> None:
        super().__init__(device)
        self.host, self.port = host, port
        self._server: asyncio.base_events.Server | None = None
        self._writers: set[asyncio.StreamWriter] = set()
        self._pending: asyncio.Task | None = None
        self._handlers: set[asyncio.Task] = set()

    async def start(self) -> "TcpSerialServer":
        await self._listen()
        self.device.faults.subscribe(self._on_fault)
        if self.device.faults.drop_link:
            await self._close_server()
        return self

    async def _listen(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port)
        if self.port == 0:
            self.port = self._server.sockets[0].getsockname()[1]

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self._writers.add(writer)
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        try:
            while True:
                try:
                    line = await reader.readuntil(b"\n")
                except asyncio.LimitOverrunError:
                    await reader.read(65536)
                    continue
                except (asyncio.IncompleteReadError, ConnectionError):
                    return
                self._begin()
                try:
                    reply = await self.reply_for(line)
                    if reply is not None:
                        writer.write(reply)
                        await writer.drain()
                finally:
                    self._end()
        except ConnectionError:
            return
        finally:
            self._writers.discard(writer)
            if task is not None:
                self._handlers.discard(task)
            writer.close()

    async def _close_server(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
        # Closing a connection ends its handler (the reader sees end of file); cancelling the
        # handler instead trips an asyncio 3.11 bug in StreamReaderProtocol.
        for writer in list(self._writers):
            writer.close()
        if server is not None:
            await server.wait_closed()

    async def _reopen(self) -> None:
        await self._listen()

    async def stop(self) -> None:
        self.device.faults.unsubscribe(self._on_fault)
        await self.settled()
        await self._close_server()
        if self._handlers:
            await asyncio.gather(*self._handlers, return_exceptions=True)

    async def __aenter__(self) -> "TcpSerialServer":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()


class SerialPortServer(_LineServer):
    """The ASCII protocol on a named serial port (a real UART, or one end of a socat pair)."""

    def __init__(self, device: MountDevice, port: str, baudrate: int = 115200) -> None:
        super().__init__(device)
        self.path, self.baudrate = port, baudrate
        self._task: asyncio.Task | None = None
        self._writer: asyncio.StreamWriter | None = None

    async def start(self) -> "SerialPortServer":
        import serial as pyserial
        import serial_asyncio_fast

        try:
            reader, writer = await serial_asyncio_fast.open_serial_connection(url=self.path, baudrate=self.baudrate)
        except (OSError, pyserial.SerialException) as exc:
            raise ConfigError(f"cannot open serial port {self.path}: {exc}") from exc
        self._writer = writer
        self._task = asyncio.get_running_loop().create_task(self._serve(reader, writer))
        return self

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        while True:
            try:
                line = await reader.readuntil(b"\n")
            except asyncio.LimitOverrunError:
                await reader.read(65536)
                continue
            except (asyncio.IncompleteReadError, OSError):
                return
            self._begin()
            try:
                reply = await self.reply_for(line)
                if reply is not None and not self.device.faults.drop_link:
                    writer.write(reply)
            finally:
                self._end()

    async def stop(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        if self._task is not None:
            await asyncio.gather(self._task, return_exceptions=True)
            self._task = None
