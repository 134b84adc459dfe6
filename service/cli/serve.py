"""``xymount serve``: run the control service, on real hardware or on the simulated mount.

    xymount serve --config FILE                    # real hardware, as the file's link says
    xymount serve --simulator [--port N] [--data-dir DIR] [--sim-config FILE] [--sim-speed X]

Three processes: this one serves HTTP (the API, the database, calibration runs, fits); the
controller process (``xymount controller``) runs the command cycle and owns the link to the
drive; with ``--simulator`` the simulated mount (``xymount simulator``) is a third, serving Modbus
TCP on a free loopback port, which the controller reaches through the real Modbus driver exactly
as it would a drive.  Target time then follows the device's clock (which ``--sim-speed`` can make
run faster than real time).  The simulated device is of the configuration's ``mount`` kind
(``altaz``, ``equatorial``, ``xy-ew``: its axis travel, starting at the park position) unless
``--sim-config`` gives its configuration.  Without ``--config``, ``--simulator`` uses a built-in site
(43.82 N, 125.28 E) and the default limits.  If a controller already answers on the data
directory's socket (this ``serve`` was killed and started again), it re-attaches to it instead
of starting one; it stops only the processes it started.

The service prints its URL, the API docs URL and the bearer token (from ``XYMOUNT_TOKEN`` or the
configuration; generated for ``--simulator`` when neither is set), then serves until Ctrl-C.
Port 0 lets the OS choose a free port; the printed URL has the real one.

The URL is printed only once the service has started (database, audit log, link, cycle).  A
start that fails (a data directory that is a file or on a read-only file system, a port in use)
exits with a non-zero status and one line naming the cause, never a traceback, so a restart
policy sees the failure.
"""

from __future__ import annotations

import asyncio
import logging
import os
import queue
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time

from service.errors import ConfigError, StartupError, XymountError

DEVICE_TICK_S = 0.02  # how often the simulated device runs its clock between requests


class SimulatorThread:
    """The simulated mount on Modbus TCP, in its own thread and event loop (like a separate device).

    :meth:`call` runs a function in the simulator's thread (to inject faults or read the truth).
    """

    def __init__(self, sim_config=None, speed: float = 1.0, host: str = "127.0.0.1", port: int = 0,
                 realtime_priority: int = 0) -> None:
        self.realtime_priority = realtime_priority
        self.sim_config = sim_config
        self.speed = float(speed)
        self.host, self.port = host, port
        self.device = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._server = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._stop: asyncio.Event | None = None

    def start(self) -> "SimulatorThread":
        self._thread = threading.Thread(target=self._main, name="xymount-simulator", daemon=True)
        self._thread.start()
        if not self._ready.wait(10.0):
            raise XymountError("the simulated mount did not start within 10 s")
        if self._error is not None:
            raise ConfigError(f"cannot start the simulated mount: {self._error}") from self._error
        return self

    def _main(self) -> None:
        if self.realtime_priority:
            # A drive answers from a processor of its own; in a thread of a busy process the
            # simulated one gets the next best thing when permitted: a real-time thread.
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (AttributeError, OSError):
                pass
        asyncio.run(self._serve())

    async def _serve(self) -> None:
        from simulator.clock import SimClock
        from simulator.config import SimulatorConfig
        from simulator.device import MountDevice
        from simulator.modbus_server import ModbusTcpDeviceServer

        try:
            self._loop = asyncio.get_running_loop()
            self._stop = asyncio.Event()
            self.device = MountDevice(self.sim_config or SimulatorConfig(), SimClock(speed=self.speed))
            self._server = await ModbusTcpDeviceServer(self.device, self.host, self.port).start()
            self.port = self._server.port
        except BaseException as exc:  # reported to the starting thread
            self._error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            # Keep the device's clock-driven behaviour (its watchdog, the axes braking) current
            # even when no request arrives, e.g. after the link is cut.
            while not self._stop.is_set():
                self.device.update()
                try:
                    await asyncio.wait_for(self._stop.wait(), DEVICE_TICK_S)
                except asyncio.TimeoutError:
                    pass
        finally:
            await self._server.stop()

    @property
    def url(self) -> str:
        return f"modbus-tcp://{self.host}:{self.port}"

    def call(self, fn, *args, timeout_s: float = 5.0):
        """Run ``fn(*args)`` in the simulator's thread and return its result."""
        async def run():
            result = fn(*args)
            if asyncio.iscoroutine(result):
                result = await result
            return result

        return asyncio.run_coroutine_threadsafe(run(), self._loop).result(timeout_s)

    def utc_epoch_unix_s(self) -> float:
        """The Unix time that the device clock's zero corresponds to."""
        return time.time() - self.call(self.device.clock.now_s)

    def stop(self) -> None:
        if self._loop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(10.0)


class SimulatorProcess:
    """``xymount simulator --modbus-tcp 127.0.0.1:0`` in a child process of its own, like a drive."""

    def __init__(self, sim_config_path: str | None = None, speed: float = 1.0, realtime_priority: int = 0,
                 sim_config_data: dict | None = None) -> None:
        self.realtime_priority = realtime_priority
        self.sim_config_path = sim_config_path
        #: A configuration (``--sim-config``'s JSON) to use when no file is given: written to a
        #: temporary file for the child to read at start-up, and removed once it has started.
        self.sim_config_data = sim_config_data
        self.speed = float(speed)
        self.url: str | None = None
        self.proc: subprocess.Popen | None = None
        self._lines: queue.Queue = queue.Queue()

    def start(self, timeout_s: float = 30.0) -> "SimulatorProcess":
        if self.sim_config_path or self.sim_config_data is None:
            return self._start(self.sim_config_path, timeout_s)
        import json
        import tempfile

        fd, path = tempfile.mkstemp(prefix="xymount-simulator-", suffix=".json")
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                json.dump(self.sim_config_data, f)
            return self._start(path, timeout_s)
        finally:
            os.unlink(path)

    def _start(self, sim_config_path: str | None, timeout_s: float) -> "SimulatorProcess":
        from service.control.scheduling import CHILD_PROCESS_OPTIONS

        cmd = [sys.executable, "-m", "service.cli", "simulator", "--modbus-tcp", "127.0.0.1:0",
               "--speed", repr(self.speed)]
        if sim_config_path:
            cmd += ["--config", str(sim_config_path)]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                                     **CHILD_PROCESS_OPTIONS)
        if self.realtime_priority:
            # A drive answers from a processor of its own: with cycle.realtime_priority the
            # simulated one gets the next best thing, SCHED_FIFO (where permitted).
            try:
                os.sched_setscheduler(self.proc.pid, os.SCHED_FIFO, os.sched_param(self.realtime_priority))
            except (AttributeError, OSError):
                pass
        self._pump_thread = threading.Thread(target=self._pump, name="xymount-simulator-output", daemon=True)
        self._pump_thread.start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=0.2)
            except queue.Empty:
                line = None
            if line is not None and line.startswith("simulator: modbus-tcp on "):
                self.url = "modbus-tcp://" + line.removeprefix("simulator: modbus-tcp on ").strip()
            elif line is not None and line.startswith("simulator: ready") and self.url:
                return self
            elif line is None and self.proc.poll() is not None:
                raise ConfigError(f"the simulated mount exited at start-up (status {self.proc.returncode})")
            if time.monotonic() > deadline:
                self.stop()
                raise XymountError(f"the simulated mount did not start within {timeout_s:g} s")

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self._lines.put(line.rstrip("\n"))

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def stop(self, timeout_s: float = 10.0) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        if self.proc is not None:
            self._pump_thread.join(5.0)
            if self.proc.stdout is not None and not self.proc.stdout.closed:
                self.proc.stdout.close()


def simulator_for_mount(config) -> dict:
    """A simulator configuration (the JSON of ``--sim-config``) for the configured mount kind: its
    axes cover the service's travel (the simulator works in the two axis angles whatever the
    kind), starting at the park position.  ``xymount serve --simulator`` uses it for a configuration
    whose ``mount`` is not ``xy`` (for ``xy``, the simulator's own defaults) unless ``--sim-config``
    gives a file."""
    axes = config.axes
    start_l, start_b = config.park_position()
    return {"axes": {"L": {"min_deg": max(-180.0, axes.L.min_deg - 5.0), "max_deg": min(180.0, axes.L.max_deg + 5.0)},
                     "B": {"min_deg": max(-90.0, axes.B.min_deg - 5.0), "max_deg": min(90.0, axes.B.max_deg + 5.0)}},
            "start": {"l_deg": start_l, "b_deg": start_b}}


def simulator_service_config(config, speed: float):
    """The service configuration adjusted to the simulator: its watchdog counts device seconds."""
    link = config.link.model_copy(update={"watchdog_timeout_s": min(65.0, config.link.watchdog_timeout_s * speed)})
    return config.with_changes(link=link)


def register(subparsers) -> None:
    p = subparsers.add_parser("serve", help="run the control service (REST API and command cycle)",
                              description="Run the control service (REST API and command cycle), on real "
                                          "hardware or on the simulated mount.\n\n" + __doc__.split("\n\n")[1],
                              formatter_class=__import__("argparse").RawDescriptionHelpFormatter)
    p.add_argument("--config", metavar="FILE", help="service configuration (JSON; docs/configuration.md)")
    p.add_argument("--simulator", action="store_true", help="run the simulated mount and connect to it over Modbus TCP")
    p.add_argument("--sim-config", metavar="FILE",
                   help="the simulated mount's configuration (docs/protocol.md; default: one for the "
                        "configuration's mount kind)")
    p.add_argument("--sim-speed", type=float, default=1.0, metavar="X",
                   help="the simulated clock's speed factor (default 1 = real time)")
    p.add_argument("--host", default=None, help="address to bind (default from the config: 127.0.0.1)")
    p.add_argument("--port", type=int, default=None, help="port to bind (0 = any free port; default 8000)")
    p.add_argument("--alpaca-port", type=int, default=None, metavar="N",
                   help="ASCOM Alpaca port (default 11111; 0 = any free port; -1 = off)")
    p.add_argument("--indi-port", type=int, default=None, metavar="N",
                   help="INDI port (default 7624; 0 = any free port; -1 = off)")
    p.add_argument("--alpaca-discovery-port", type=int, default=None, metavar="N",
                   help="UDP port answering Alpaca discovery (default 32227; 0 = any free port; -1 = off)")
    p.add_argument("--data-dir", default=None, metavar="DIR", help="where the database lives (default xymount-data)")
    p.add_argument("--log-level", default="info", choices=("debug", "info", "warning", "error"))
    p.set_defaults(handler=run)


def build(args):
    """(config, token, simulator or None) from the command-line arguments."""
    from service.config import SIMULATOR_SITE, ServiceConfig, load_config

    if args.config:
        config = load_config(args.config)
    elif args.simulator:
        config = ServiceConfig.model_validate({"site": SIMULATOR_SITE})
    else:
        raise ConfigError("give --config FILE for real hardware, or --simulator")
    server = config.server
    if args.host is not None or args.port is not None:
        server = server.model_copy(update={k: v for k, v in (("host", args.host), ("port", args.port)) if v is not None})
        if not 0 <= server.port <= 65535:
            raise ConfigError(f"--port must be within 0-65535, got {server.port}")
        config = config.with_changes(server=server)
    if args.data_dir is not None:
        config = config.with_changes(data_dir=args.data_dir)
    config = _protocol_options(config, args)
    token = config.resolved_token()
    generated = False
    if token is None:
        if not args.simulator:
            raise ConfigError("no API token: set XYMOUNT_TOKEN or the config's token (at least 16 characters)")
        token, generated = secrets.token_urlsafe(24), True
    simulator = None
    if args.simulator:
        if not args.sim_speed > 0:
            raise ConfigError(f"--sim-speed must be positive, got {args.sim_speed}")
        from simulator.config import load_config as load_sim_config

        if args.sim_config:
            load_sim_config(args.sim_config)  # refuse a bad file here, with its message
        # Without --sim-config, the simulated device is of the configured mount kind.
        data = None if args.sim_config or config.mount == "xy" else simulator_for_mount(config)
        simulator = SimulatorProcess(args.sim_config, args.sim_speed, realtime_priority=config.cycle.realtime_priority,
                                     sim_config_data=data)
        config = simulator_service_config(config, args.sim_speed)
    elif args.sim_config:
        raise ConfigError("--sim-config needs --simulator")
    return config, token, generated, simulator


def _protocol_options(config, args):
    """--alpaca-port, --alpaca-discovery-port, --indi-port (-1 switches one off)."""
    alpaca, indi = config.alpaca, config.indi
    for flag, value in (("--alpaca-port", args.alpaca_port), ("--indi-port", args.indi_port),
                        ("--alpaca-discovery-port", args.alpaca_discovery_port)):
        if value is not None and not -1 <= value <= 65535:
            raise ConfigError(f"{flag} must be within 0-65535 (or -1 for off), got {value}")
    if args.alpaca_port is not None:
        alpaca = alpaca.model_copy(update={"enabled": args.alpaca_port >= 0, "port": max(args.alpaca_port, 0)})
    if args.alpaca_discovery_port is not None:
        alpaca = alpaca.model_copy(update={"discovery": args.alpaca_discovery_port >= 0,
                                           "discovery_port": max(args.alpaca_discovery_port, 0)})
    if args.indi_port is not None:
        indi = indi.model_copy(update={"enabled": args.indi_port >= 0, "port": max(args.indi_port, 0)})
    return config.with_changes(alpaca=alpaca, indi=indi)


def bind_socket(host: str, port: int) -> socket.socket:
    """The HTTP API's listening socket (the protocol servers bind theirs the same way)."""
    from service.telescope.sockets import bind_tcp

    return bind_tcp(host, port, "the HTTP API", backlog=128)


def _exit_cleanly(signum, frame) -> None:
    raise SystemExit(0)


def check_data_dir(config) -> None:
    """Open (and create) the database once before anything starts: a bad data directory fails here."""
    from service.store import Store

    Store(config.data_dir).close()


def run(args) -> int:
    import uvicorn

    from service.api.app import create_app
    from service.control.process import ControllerProcess, controller_answers, default_socket_path
    from service.control.scheduling import limit_blas_threads, lower_priority
    from service.telescope.sockets import bind_protocol_sockets

    config, token, generated, simulator = build(args)
    check_data_dir(config)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if logging.getLogger().getEffectiveLevel() > logging.DEBUG:
        logging.getLogger("pymodbus").setLevel(logging.CRITICAL)
    # This process stays ordinary, but its analyses must not take every core (docs/service.md).
    limit_blas_threads(config.api.analysis_blas_threads)
    sock = bind_socket(config.server.host, config.server.port)
    try:
        protocols = bind_protocol_sockets(config)
    except BaseException:
        sock.close()
        raise
    host, port = sock.getsockname()[:2]
    shown_host = f"[{host}]" if ":" in host else host
    url = f"http://{shown_host}:{port}"
    socket_path = default_socket_path(config.data_dir)
    controller = None
    # uvicorn shuts down gracefully on SIGINT/SIGTERM, then re-raises the signal: make that a
    # clean exit (status 0) that still runs the clean-up below, for Ctrl-C and `docker stop`.
    signal.signal(signal.SIGTERM, _exit_cleanly)
    try:
        if controller_answers(socket_path):
            simulator = None
            print(f"xymount: a controller already runs on {socket_path}: attaching to it "
                  "(it keeps running when this service stops)", flush=True)
        else:
            if simulator is not None:
                simulator.start()
                config = config.with_changes(link=config.link.model_copy(update={"url": simulator.url}))
                print(f"xymount: simulated mount on {simulator.url} (process {simulator.pid}, clock speed "
                      f"{simulator.speed:g}x)", flush=True)
            else:
                print(f"xymount: mount link {config.link.url}", flush=True)
            controller = ControllerProcess(config, socket_path, device_clock=simulator is not None,
                                           speed=simulator.speed if simulator is not None else 1.0,
                                           log_level=args.log_level).start()
            print(f"xymount: controller process {controller.pid} on {socket_path}", flush=True)

        def announce() -> None:
            print(f"xymount: serving {url}/api/v1 (API docs: {url}/docs); data in {config.data_dir}", flush=True)
            if protocols.alpaca_url is not None:
                auth = "HTTP Basic auth" if config.alpaca.username else "no authentication"
                discovery = (f"discovery on UDP {protocols.discovery_port}" if protocols.discovery_port is not None
                             else "discovery off")
                print(f"xymount: ASCOM Alpaca: {protocols.alpaca_url} (telescope 0; {discovery}; {auth})", flush=True)
            if protocols.indi_address is not None:
                print(f"xymount: INDI: {protocols.indi_address} (device {config.indi.device_name!r})", flush=True)
            print(f"xymount: web pages at {url}/ (mount), {url}/calibration, {url}/workbench", flush=True)
            if generated:
                print(f"xymount: token {token}", flush=True)
                print("xymount: send it as 'Authorization: Bearer <token>' on every call that changes anything; "
                      "set XYMOUNT_TOKEN to choose your own", flush=True)
            else:
                print("xymount: token from XYMOUNT_TOKEN or the configuration file", flush=True)

        # Its children are started (they keep the ordinary nice value): with api.nice above 0
        # this process now steps back for the cycle.
        lower_priority(config.api.nice)
        app = create_app(config, token=token, controller_socket=socket_path, protocols=protocols,
                         on_ready=announce)
        server = uvicorn.Server(uvicorn.Config(app, log_level=args.log_level, access_log=False, lifespan="on",
                                               loop="auto", http="auto"))
        app.state.should_exit = lambda: server.should_exit  # the event streams end when the server does
        interrupted = False
        try:
            server.run(sockets=[sock])
        except (KeyboardInterrupt, SystemExit) as exc:
            interrupted = isinstance(exc, KeyboardInterrupt) or exc.code in (0, None)
        if not server.started and not interrupted:
            raise StartupError(f"cannot start: {app.state.startup_error or 'see the log above'}")
    except (KeyboardInterrupt, SystemExit):
        pass
    finally:
        sock.close()
        protocols.close()
        if controller is not None:
            controller.stop()  # the controller stops a moving mount before it exits
        if simulator is not None:
            simulator.stop()
    print("xymount: stopped", file=sys.stderr, flush=True)
    return 0
