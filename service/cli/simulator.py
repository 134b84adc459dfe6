"""``xymount simulator``: run the simulated mount on one or more links until interrupted.

    xymount simulator --modbus-tcp 127.0.0.1:0 [--modbus-rtu pty|PATH] [--serial pty|PATH]
                      [--serial-tcp HOST:PORT] [--config FILE] [--speed X]

Port 0 lets the OS pick a free port; ``pty`` makes a pseudo-terminal.  Each link is announced on
standard output as ``simulator: LINK on ADDRESS`` (the address to give ``xymount probe`` or a
driver URL), then ``simulator: ready``.  All links share one device, so a position commanded
over Modbus is read back over the ASCII protocol.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
import sys

from service.errors import ConfigError

DRIVE_SLICE_US = 100.0


def register(subparsers) -> None:
    p = subparsers.add_parser("simulator", help="run the simulated X-Y mount (Modbus TCP/RTU, ASCII serial)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--modbus-tcp", metavar="HOST:PORT", help="serve Modbus TCP (port 0: any free port)")
    p.add_argument("--modbus-rtu", metavar="PATH", help="serve Modbus RTU on a serial port, or 'pty'")
    p.add_argument("--serial", metavar="PATH", help="serve the ASCII protocol on a serial port, or 'pty'")
    p.add_argument("--serial-tcp", metavar="HOST:PORT", help="serve the ASCII protocol on TCP")
    p.add_argument("--baudrate", type=int, default=115200, help="for named serial ports (default 115200)")
    p.add_argument("--config", metavar="FILE", help="simulator configuration (JSON; see docs/protocol.md)")
    p.add_argument("--speed", type=float, default=1.0, help="device clock speed factor (default 1)")
    p.set_defaults(handler=run)


def parse_host_port(text: str, option: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or int(port) > 65535:
        raise ConfigError(f"{option} wants HOST:PORT (port 0-65535), got {text!r}")
    return host, int(port)


def run(args) -> int:
    links = [args.modbus_tcp, args.modbus_rtu, args.serial, args.serial_tcp]
    if not any(links):
        raise ConfigError("give at least one link: --modbus-tcp, --modbus-rtu, --serial or --serial-tcp")
    if not args.speed > 0:
        raise ConfigError(f"--speed must be positive, got {args.speed}")
    from service.control.scheduling import keep_running_in_the_background, limit_blas_threads, request_short_slice

    # The simulated drive stands for electronics with a processor of their own: its replies
    # should not wait behind busy processes either (a short slice; no privilege needed), and its
    # small numerics need no thread pool.
    request_short_slice(DRIVE_SLICE_US)
    limit_blas_threads(1)
    keep_running_in_the_background()  # serve starts it in a process group of its own
    try:
        asyncio.run(serve(args))
    except KeyboardInterrupt:
        pass
    return 0


async def serve(args) -> None:
    from simulator.clock import SimClock
    from simulator.config import SimulatorConfig, load_config
    from simulator.device import MountDevice
    from simulator.modbus_server import ModbusRtuDeviceServer, ModbusTcpDeviceServer
    from simulator.serial_server import PtySerialServer, SerialPortServer, TcpSerialServer

    config = load_config(args.config) if args.config else SimulatorConfig()
    device = MountDevice(config, SimClock(speed=args.speed))
    servers = []

    def announce(link: str, where: str) -> None:
        print(f"simulator: {link} on {where}", flush=True)

    try:
        if args.modbus_tcp:
            host, port = parse_host_port(args.modbus_tcp, "--modbus-tcp")
            server = await ModbusTcpDeviceServer(device, host, port).start()
            servers.append(server)
            announce("modbus-tcp", f"{host}:{server.port}")
        if args.modbus_rtu:
            path = None if args.modbus_rtu == "pty" else args.modbus_rtu
            server = await ModbusRtuDeviceServer(device, path, args.baudrate).start()
            servers.append(server)
            announce("modbus-rtu", server.controller_path)
        if args.serial:
            if args.serial == "pty":
                server = await PtySerialServer(device).start()
            else:
                server = await SerialPortServer(device, args.serial, args.baudrate).start()
            servers.append(server)
            announce("serial", server.path)
        if args.serial_tcp:
            host, port = parse_host_port(args.serial_tcp, "--serial-tcp")
            server = await TcpSerialServer(device, host, port).start()
            servers.append(server)
            announce("serial-tcp", f"{host}:{server.port}")
    except OSError as exc:
        for server in servers:
            await server.stop()
        raise ConfigError(f"cannot start the simulator: {exc.strerror or exc}") from exc

    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    print(f"simulator: ready (clock speed {args.speed:g}x, watchdog {device.watchdog_timeout_s:g} s "
          f"of device time); Ctrl-C to stop", flush=True)
    # No periodic tick: the device integrates up to "now" on each request, exactly (watchdog
    # included), so an idle simulator sleeps and does not disturb the link's latency.
    try:
        await stop.wait()
    finally:
        for server in servers:
            await server.stop()
        print("simulator: stopped", file=sys.stderr, flush=True)
