"""Modbus TCP and RTU servers for the simulated mount: a thin shell around the device core.

The register image is a pymodbus ``SimDevice`` (the non-deprecated datastore of pymodbus 3.16)
whose ``action`` hook runs on every request: before a read it refreshes the registers asked
for from :class:`~simulator.device.MountDevice`; on a write it decodes the new register values
with :mod:`drivers.modbus_codec` and calls the device.  Device refusals become Modbus exception
replies (ILLEGAL_VALUE for limits, DEVICE_FAILURE for a latched fault).

Link faults are applied here: ``reply_delay_s`` holds the reply back, ``corrupt_probability``
flips a data bit behind the block CRC, and ``drop_link`` closes the TCP server and its
connections (they reopen on the same port when the fault clears) or cuts the RTU cable.
"""

from __future__ import annotations

import asyncio

from pymodbus.constants import ExcCodes
from pymodbus.framer import FramerType
from pymodbus.server import ModbusSerialServer, ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from drivers import modbus_codec as mc
from service.errors import DeviceFaultError, InputError, LimitError
from simulator.link_drop import DropLinkMixin
from simulator.device import MountDevice
from simulator.ptylink import PtyCable


def build_register_image(device: MountDevice, action) -> SimDevice:
    """The SimDevice for ``device``: read-only info/encoder/camera blocks, a read-write control area."""
    info = mc.encode_info(device.info, device.capabilities)
    control = [0] * mc.CONTROL_COUNT
    control[mc.WATCHDOG_TIMEOUT_ADDRESS - mc.CONTROL_ADDRESS] = round(device.watchdog_timeout_s * 1000)
    return SimDevice(
        id=mc.DEVICE_ID,
        simdata=[
            SimData(mc.INFO_ADDRESS, values=info, datatype=DataType.REGISTERS, readonly=True),
            SimData(mc.ENCODER_ADDRESS, count=mc.ENCODER_COUNT, datatype=DataType.REGISTERS, readonly=True),
            SimData(mc.CAMERA_RESULT_ADDRESS, count=mc.CAMERA_RESULT_COUNT, datatype=DataType.REGISTERS,
                    readonly=True),
            SimData(mc.CONTROL_ADDRESS, values=control, datatype=DataType.REGISTERS),
        ],
        action=action,
    )


class ModbusDeviceHandler:
    """The ``action`` hook: connects register traffic to the device."""

    def __init__(self, device: MountDevice) -> None:
        self.device = device
        self.in_flight = 0
        self._quiet = asyncio.Event()
        self._quiet.set()

    async def quiet(self) -> None:
        """Wait until no request is being held back by ``reply_delay_s``."""
        await self._quiet.wait()

    async def handle(self, function_code: int, start_address: int, address: int, count: int,
                     registers: list[int], set_values) -> ExcCodes | None:
        device = self.device
        if function_code != mc.FC_READ_WRITE_MULTIPLE or set_values is not None:
            device.transactions[f"fc{function_code}"] += 1  # function 23 comes twice: count it once
        if function_code == mc.FC_READ_WRITE_MULTIPLE and not device.capabilities & mc.CAPABILITY_EXCHANGE:
            return ExcCodes.ILLEGAL_FUNCTION  # a drive without the cycle transaction
        delay_s = device.faults.reply_delay_s
        # Function 23 comes here twice, write then read: its reply is held back once, after the
        # write was taken (as a slow device would still act on the command it answers late).
        if function_code == mc.FC_READ_WRITE_MULTIPLE and set_values is not None:
            delay_s = 0.0
        if delay_s > 0.0:
            self.in_flight += 1
            self._quiet.clear()
            try:
                await asyncio.sleep(delay_s)
            finally:
                self.in_flight -= 1
                if not self.in_flight:
                    self._quiet.set()
        end = address + count
        if set_values is None:
            self._refresh(registers, start_address, address, end)
            if device.corrupt_this_reply():
                # Flip one data bit of the first register asked for; any transport CRC is
                # computed afterwards, so only the block CRC can catch it.
                registers[address - start_address] ^= 0x0004
            return None
        values = list(set_values)
        try:
            self._write(registers, start_address, address, values)
        except (LimitError, InputError):
            return ExcCodes.ILLEGAL_VALUE
        except DeviceFaultError:
            return ExcCodes.DEVICE_FAILURE
        return None

    def _refresh(self, registers: list[int], base: int, start: int, end: int) -> None:
        device = self.device

        def overlaps(block_start: int, block_count: int) -> bool:
            return start < block_start + block_count and end > block_start

        if overlaps(mc.INFO_ADDRESS, mc.INFO_COUNT):
            regs = mc.encode_info(device.info, device.capabilities)
            registers[mc.INFO_ADDRESS - base:mc.INFO_ADDRESS - base + mc.INFO_COUNT] = regs
        if overlaps(mc.ENCODER_ADDRESS, mc.ENCODER_COUNT):
            regs = mc.encode_encoder_block(device.encoder_block())
            registers[mc.ENCODER_ADDRESS - base:mc.ENCODER_ADDRESS - base + mc.ENCODER_COUNT] = regs
        if overlaps(mc.WATCHDOG_TIMEOUT_ADDRESS, 1):  # the device's value, whoever set it
            registers[mc.WATCHDOG_TIMEOUT_ADDRESS - base] = round(device.watchdog_timeout_s * 1000)
        if overlaps(mc.CAMERA_RESULT_ADDRESS, mc.CAMERA_RESULT_COUNT):
            regs = mc.encode_camera_result(device.last_camera.block())
            registers[mc.CAMERA_RESULT_ADDRESS - base:mc.CAMERA_RESULT_ADDRESS - base + mc.CAMERA_RESULT_COUNT] = regs

    def _write(self, registers: list[int], base: int, address: int, values: list[int]) -> None:
        device = self.device
        lo = mc.CONTROL_ADDRESS
        image = registers[lo - base:lo - base + mc.CONTROL_COUNT]
        image[address - lo:address - lo + len(values)] = values
        touched = range(address, address + len(values))

        def reg(addr: int) -> int:
            return image[addr - lo]

        if mc.WATCHDOG_TIMEOUT_ADDRESS in touched:
            device.set_watchdog_timeout_s(reg(mc.WATCHDOG_TIMEOUT_ADDRESS) / 1000.0)
        if mc.HEARTBEAT_ADDRESS in touched:
            device.heartbeat()
        if mc.COMMAND_ADDRESS in touched:
            request = mc.decode_motion(image[mc.MOTION_ADDRESS - lo:mc.MOTION_ADDRESS - lo + mc.MOTION_COUNT])
            if request.command == mc.Command.MOVE_POSITION:
                device.command_position_counts(request.l_counts, request.b_counts)
            elif request.command == mc.Command.MOVE_TRACK:
                device.command_track_counts(request.l_counts, request.b_counts,
                                            request.l_rate_microdeg_s / 1e6, request.b_rate_microdeg_s / 1e6)
            elif request.command == mc.Command.MOVE_RATE:
                device.command_rate(request.l_rate_microdeg_s / 1e6, request.b_rate_microdeg_s / 1e6)
            elif request.command == mc.Command.STOP:
                device.stop()
            elif request.command == mc.Command.RESET_FAULT:
                device.reset_fault()
            else:
                device.heartbeat()  # NONE: a no-op that still counts as contact
        if mc.CAMERA_TRIGGER_ADDRESS in touched and reg(mc.CAMERA_TRIGGER_ADDRESS):
            start = mc.CAMERA_REQUEST_ADDRESS - lo
            star_l, star_b = mc.decode_camera_request(image[start:start + 4])
            device.heartbeat()
            device.camera_offset(star_l / 1e6, star_b / 1e6)


class _PymodbusDeviceServer(DropLinkMixin):
    """What the TCP and RTU servers share: a pymodbus server over the device's register image."""

    device: MountDevice
    handler: ModbusDeviceHandler

    async def _close_server(self) -> None:
        if self._server is not None:
            server, self._server = self._server, None
            await server.shutdown()

    async def quiet(self) -> None:
        await self.handler.quiet()

    async def stop(self) -> None:
        self.device.faults.unsubscribe(self._on_fault)
        await self.settled()
        await self._close_server()


class ModbusTcpDeviceServer(_PymodbusDeviceServer):
    """The device on Modbus TCP.  ``port=0`` lets the OS choose; :attr:`port` tells which."""

    def __init__(self, device: MountDevice, host: str = "127.0.0.1", port: int = 0) -> None:
        self.device = device
        self.host = host
        self.port = port
        self.handler = ModbusDeviceHandler(device)
        self._image = build_register_image(device, self.handler.handle)
        self._server: ModbusTcpServer | None = None
        self._pending: asyncio.Task | None = None

    async def start(self) -> "ModbusTcpDeviceServer":
        await self._listen()
        self.device.faults.subscribe(self._on_fault)
        if self.device.faults.drop_link:
            await self._close_server()
        return self

    async def _listen(self) -> None:
        server = ModbusTcpServer(self._image, address=(self.host, self.port))
        await server.serve_forever(background=True)
        if self.port == 0:
            self.port = server.transport.sockets[0].getsockname()[1]
        self._server = server

    async def _reopen(self) -> None:
        await self._listen()

    async def __aenter__(self) -> "ModbusTcpDeviceServer":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()


class ModbusRtuDeviceServer(_PymodbusDeviceServer):
    """The device on Modbus RTU.

    With ``port=None`` it makes a :class:`~simulator.ptylink.PtyCable` and serves on one end;
    the controller opens :attr:`controller_path`, and a dropped link cuts the cable.  With a
    port name it serves on that port, and a dropped link closes the port until the fault clears.
    """

    def __init__(self, device: MountDevice, port: str | None = None, baudrate: int = 115200) -> None:
        self.device = device
        self.baudrate = baudrate
        self._cable = PtyCable(cut=lambda: self.device.faults.drop_link) if port is None else None
        self.port = self._cable.device_path if self._cable else port
        self.controller_path = self._cable.controller_path if self._cable else port
        self.handler = ModbusDeviceHandler(device)
        self._image = build_register_image(device, self.handler.handle)
        self._server: ModbusSerialServer | None = None
        self._pending: asyncio.Task | None = None

    async def start(self) -> "ModbusRtuDeviceServer":
        if self._cable is not None:
            self._cable.start()
        else:
            self.device.faults.subscribe(self._on_fault)
        if self._cable is not None or not self.device.faults.drop_link:
            await self._open()
        return self

    async def _open(self) -> None:
        server = ModbusSerialServer(self._image, framer=FramerType.RTU, port=self.port,
                                    baudrate=self.baudrate)
        await server.serve_forever(background=True)
        self._server = server

    async def _reopen(self) -> None:
        await self._open()

    async def stop(self) -> None:
        await super().stop()
        if self._cable is not None:
            self._cable.close()

    async def __aenter__(self) -> "ModbusRtuDeviceServer":
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.stop()
