"""Run the whole service for a test: simulator, controller process, and uvicorn on a free port.

Everything is real and each part has a process of its own, as users run them: the simulated
device (``tests/sim_process.py``, with a pipe through which a test injects faults and reads the
truth), the controller (``xymount controller``, reaching the device through the Modbus driver),
and the API (``xymount serve``, attached to the controller's socket); the test talks to it with
httpx.  Ports come from the OS.

:class:`ThreadController` hosts a controller on an in-memory mount (``tests/fake_mount.py``) in
a thread of the test process instead, behind the same socket server, for the API's unit tests.
"""

from __future__ import annotations

import asyncio
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import httpx
import uvicorn

from service.api.app import create_app
from service.config import ServiceConfig
from service.cli.serve import bind_socket, simulator_service_config
from service.control.process import ControllerProcess, default_socket_path
from tests.sim_process import SimulatorProcess

TOKEN = "test-token-0123456789abcdef"
SITE = {"latitude_deg": 43.82, "longitude_deg": 125.28, "height_m": 250.0, "dut1_s": 0.0}


def fast_axes() -> tuple:
    """(simulator config, service ``axes`` section) for a mount that slews at 10 deg/s: tests of what
    clients see (protocols) need slews, not the default 3 deg/s drive's patience."""
    from simulator.config import AxisConfig, SimulatorConfig

    sim = SimulatorConfig(axis_l=AxisConfig(-100.0, 100.0, max_rate_deg_s=12.0, max_accel_deg_s2=12.0),
                          axis_b=AxisConfig(-85.0, 85.0, max_rate_deg_s=12.0, max_accel_deg_s2=12.0))
    axes = {"L": {"min_deg": -95.0, "max_deg": 95.0, "max_rate_deg_s": 10.0, "max_accel_deg_s2": 10.0},
            "B": {"min_deg": -85.0, "max_deg": 85.0, "max_rate_deg_s": 10.0, "max_accel_deg_s2": 10.0}}
    return sim, axes


#: The controller asks for real-time scheduling (docs/service.md): on a busy machine an ordinary
#: process can be left waiting for 100 ms and more, longer than the link debounce forgives.
#: Where it is not permitted the controller warns and runs ordinarily, and the tests then need a
#: machine that runs it within about 60 ms of its deadlines.
CONTROLLER_PRIORITY = 20


def service_config(data_dir, **sections) -> ServiceConfig:
    # The tests run at any hour on today's real sky, and a fixed slew whose path passes the Sun
    # would be refused at some hours: they declare a solar filter.  The Sun rule has tests of its
    # own (tests/unit/test_mount_kinds.py); a test of it here gives limits.solar_filter false.
    data = {"site": SITE, "data_dir": str(data_dir), "server": {"host": "127.0.0.1", "port": 0},
            "cycle": {"realtime_priority": CONTROLLER_PRIORITY}, "limits": {"solar_filter": True}}
    for key, value in sections.items():
        data[key] = data.get(key, {}) | value if key in ("cycle", "limits") else value
    return ServiceConfig.model_validate(data)


class ServedApp:
    """Any ASGI app served by uvicorn on a free loopback port, in a thread; an httpx client to it."""

    def __init__(self, app) -> None:
        self.app = app
        self._sock = bind_socket("127.0.0.1", 0)
        self.port = self._sock.getsockname()[1]
        self.url = f"http://127.0.0.1:{self.port}"
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning", access_log=False, lifespan="on"))
        if hasattr(app, "state"):
            app.state.should_exit = lambda: self.server.should_exit  # the event streams end with the server
        self._thread = threading.Thread(target=self.server.run, kwargs={"sockets": [self._sock]}, daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 20.0
        while not self.server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                self.close()
                raise RuntimeError("the service did not start")
            time.sleep(0.01)
        # A first fit or diagnosis waits for the analysis worker to start (its imports): seconds
        # on a loaded machine.  The timeout bounds a hang; it is not a wait.
        self.http = httpx.Client(base_url=self.url + "/api/v1", timeout=60.0)
        self.root = httpx.Client(base_url=self.url, timeout=60.0)
        self.auth = {"Authorization": f"Bearer {TOKEN}"}

    def close(self) -> None:
        for client in (getattr(self, "http", None), getattr(self, "root", None)):
            if client is not None:
                client.close()
        self.server.should_exit = True
        self._thread.join(20.0)
        self._sock.close()


#: A fixed sky for the tests whose outcome depends on which stars are up: the service starts at
#: this UTC, a winter night at SITE (22:20 local time).  Today's sky changes the chosen stars by
#: the hour, and with them every fit: a verdict that is right on 99 skies of 100 (its false-alarm
#: rate is 1 %) fails a test at the time of day of the hundredth.
FIXED_SKY_UTC_UNIX_S = 1_768_485_600.0  # 2026-01-15T14:00:00Z


def device_epoch_unix_s(simulator: SimulatorProcess, sky_utc_unix_s: float | None = None) -> float:
    """The UTC of the device clock's zero: now, or such that the device clock reads
    ``sky_utc_unix_s`` at this moment (the service then sees that sky, whatever today's is)."""
    if sky_utc_unix_s is None:
        return simulator.utc_epoch_unix_s()
    return float(sky_utc_unix_s) - simulator.device.clock.now_s()


class ThreadController:
    """A controller on ``mount`` served on a Unix socket from a thread of this process."""

    def __init__(self, mount, config, time_source, socket_path) -> None:
        from service.control.cycle import Controller

        self.socket_path = socket_path
        self.controller = Controller(mount, config, time_source=time_source)
        self._ready = threading.Event()
        self._loop = None
        self._stop = None
        self._thread = threading.Thread(target=lambda: asyncio.run(self._main()), daemon=True)
        self._thread.start()
        if not self._ready.wait(20.0):
            raise RuntimeError("the controller thread did not start")

    async def _main(self) -> None:
        from service.control.server import serve_controller

        from service.errors import XymountError

        self._loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        try:
            await self.controller.mount.connect()
        except XymountError:
            pass  # the cycle starts in FAULT, as the controller process does
        await serve_controller(self.controller, self.socket_path, stop=self._stop,
                               ready=lambda server: self._ready.set())

    def close(self) -> None:
        if self._loop is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(20.0)


class FakeMountService(ServedApp):
    """The API on a controller (in a thread) driving an in-memory mount."""

    def __init__(self, config, mount, time_source=None, token: str = TOKEN) -> None:
        from service.control.cycle import WallClockTime

        socket_path = default_socket_path(config.data_dir)
        self.mount = mount
        self.host = ThreadController(mount, config, time_source or WallClockTime(), socket_path)
        try:
            super().__init__(create_app(config, token=token, controller_socket=socket_path))
        except BaseException:
            self.host.close()
            raise

    def close(self) -> None:
        super().close()
        self.host.close()


class StatusView:
    """What a test reads of the controller, taken from ``GET /status`` (the API is another process)."""

    def __init__(self, service: "RunningService") -> None:
        self._service = service

    @property
    def _status(self) -> dict:
        return self._service.status()

    @property
    def sm(self):
        s = self._status
        return SimpleNamespace(state=s["state"], reason=s["reason"], fault_reason=s["fault"],
                               history=[SimpleNamespace(new=s["state"], reason=s["reason"], cycle=s["since_cycle"])])

    @property
    def link(self):
        link = self._status["link"]
        return SimpleNamespace(ok=link["ok"], errors=link["errors"], last_good_cycle=link["last_good_cycle"])

    @property
    def encoder(self):
        enc = self._status["encoder"]
        return None if enc is None else SimpleNamespace(l_deg=enc["l_deg"], b_deg=enc["b_deg"],
                                                        device_time_s=enc["device_time_s"])

    @property
    def time_source(self):
        from service.control.cycle import DeviceClockTime

        return DeviceClockTime(self._status["controller"]["time_source"]["epoch_unix_s"])


class ApiProcess:
    """``xymount serve --config FILE`` in a child process, attached to a running controller."""

    def __init__(self, config_file: Path, *, log_level: str = "warning") -> None:
        env = dict(os.environ, XYMOUNT_TOKEN=TOKEN)
        self.proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", "--config", str(config_file),
                                      "--log-level", log_level], stdout=subprocess.PIPE, stdin=subprocess.DEVNULL,
                                     text=True, env=env)
        self.url = None
        self.protocols = SimpleNamespace(alpaca_port=None, discovery_port=None, indi_port=None)
        for line in self.proc.stdout:  # bounded: serve prints a few lines, the token line last, or exits
            if line.startswith("xymount: serving "):
                self.url = line.split()[2].removesuffix("/api/v1")
            elif line.startswith("xymount: ASCOM Alpaca: "):
                self.protocols.alpaca_port = int(re.search(r"http://[^ ]+:(\d+)", line).group(1))
                found = re.search(r"discovery on UDP (\d+)", line)
                self.protocols.discovery_port = int(found.group(1)) if found else None
            elif line.startswith("xymount: INDI: "):
                self.protocols.indi_port = int(re.search(r":(\d+) ", line).group(1))
            elif line.startswith("xymount: token"):
                break
        if self.url is None:
            self.proc.wait(20.0)
            raise RuntimeError(f"the API process did not start (status {self.proc.returncode})")
        self._pump = threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True)
        self._pump.start()

    @property
    def pid(self) -> int:
        return self.proc.pid

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(20.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._close_output()

    def kill(self) -> None:
        """SIGKILL, as a crash: no clean-up runs."""
        self.proc.kill()
        self.proc.wait(5.0)
        self._close_output()

    def _close_output(self) -> None:
        self._pump.join(5.0)
        if self._pump.is_alive():
            # A process the API started outlived it and holds its output open: closing the pipe
            # under the reading thread would block here for good, so leave both (the test that
            # cares says which process is left).
            return
        if not self.proc.stdout.closed:
            self.proc.stdout.close()


class RunningService:
    """The three parts as users run them, each in its own process: the simulated drive
    (tests/sim_process.py), the controller, and the API (``xymount serve``), on loopback."""

    def __init__(self, data_dir, *, sim_config=None, speed: float = 1.0, protocols: bool = False,
                 sky_utc_unix_s: float | None = None, **sections) -> None:
        """``protocols=True`` also serves ASCOM Alpaca (with discovery) and INDI, on free ports
        (``alpaca_address``, ``protocols.discovery_port``, ``protocols.indi_port``).
        ``sky_utc_unix_s``: the UTC the service starts at (e.g. ``FIXED_SKY_UTC_UNIX_S``); None
        for now, today's sky."""
        if protocols:
            sections.setdefault("alpaca", {"port": 0, "discovery_port": 0})
            sections.setdefault("indi", {"port": 0})
        else:  # serve would bind their fixed default ports
            sections.setdefault("alpaca", {"enabled": False})
            sections.setdefault("indi", {"enabled": False})
        data_dir = Path(data_dir)
        data_dir.mkdir(parents=True, exist_ok=True)
        self.simulator = SimulatorProcess(sim_config, speed).start()
        config = simulator_service_config(service_config(data_dir, **sections), speed)
        self.config = config.with_changes(link=config.link.model_copy(update={"url": self.simulator.url}))
        self.config_file = data_dir / "service-config.json"
        self.config_file.write_text(json.dumps(self.config.model_dump(mode="json")), encoding="utf-8")
        self.socket_path = default_socket_path(data_dir)
        self.controller_process = self.api = None
        self.auth = {"Authorization": f"Bearer {TOKEN}"}
        self.controller = StatusView(self)
        try:
            self.controller_process = ControllerProcess(
                self.config, self.socket_path, device_clock=True,
                epoch_unix_s=device_epoch_unix_s(self.simulator, sky_utc_unix_s),
                speed=speed, log_level="warning", echo=False).start()
            self.start_api()
        except BaseException:
            self.close()
            raise

    def start_api(self) -> None:
        """Start (or start again) the API process and wait until it is attached to the controller."""
        self.api = ApiProcess(self.config_file)
        self.url = self.api.url
        self.protocols = self.api.protocols
        # A first /diagnose (matplotlib's import, the plots) takes seconds on a loaded machine.
        self.http = httpx.Client(base_url=self.url + "/api/v1", timeout=60.0)
        self.root = httpx.Client(base_url=self.url, timeout=60.0)
        self.wait_for(lambda s: s["controller"]["attached"], "the API to attach to the controller")

    def kill_api(self) -> None:
        self.http.close()
        self.root.close()
        self.api.kill()

    # --- helpers ------------------------------------------------------------------------------
    def get(self, path: str, **kw) -> httpx.Response:
        return self.http.get(path, **kw)

    def post(self, path: str, json=None, *, auth: bool = True, **kw) -> httpx.Response:
        headers = dict(kw.pop("headers", {}))
        if auth:
            headers.update(self.auth)
        return self.http.post(path, json=json, headers=headers, **kw)

    def status(self) -> dict:
        r = self.get("/status")
        r.raise_for_status()
        return r.json()

    def wait_for(self, condition, what: str, max_polls: int = 3000) -> dict:
        """Poll the status (bounded: ``max_polls`` polls, ~5 ms apart) until ``condition(status)``."""
        for _ in range(max_polls):
            s = self.status()
            if condition(s):
                return s
            time.sleep(0.005)
        raise AssertionError(f"gave up waiting for {what}; last status: {s}")

    def device_call(self, fn, *args):
        return self.simulator.call(fn, *args)

    def close(self) -> None:
        for client in (getattr(self, "http", None), getattr(self, "root", None)):
            if client is not None:
                client.close()
        if self.api is not None:
            self.api.stop()
        if self.controller_process is not None:
            self.controller_process.stop()
        self.simulator.stop()

    @property
    def alpaca_address(self) -> str:
        return f"127.0.0.1:{self.protocols.alpaca_port}"

    def __enter__(self) -> "RunningService":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
