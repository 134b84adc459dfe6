"""The controller process: the command cycle, serving its local socket to the API process.

:class:`ControllerServer` listens on a Unix socket (``<data_dir>/run/controller.sock`` unless
told otherwise) for one client at a time, the API process.  A new connection replaces the old
one (an API that was restarted re-attaches; the state is the controller's, so it is the same
state).  For each :class:`~service.control.messages.Request` it runs the command's handler in a
task of its own, so a slow command (a star measurement) never holds up a ``Stop`` that arrives
after it; commands still take effect in the order they arrived, at the next cycle boundary.

After every ``SNAPSHOT_EVERY_CYCLES`` cycles it pushes a status snapshot (dropped, not queued,
while the client is not reading, so a busy API cannot make the controller's memory grow).

The client-loss watch: while the axes move (SLEWING, TRACKING), no API attached for
``cycle.client_loss_s`` (it died: the socket closed), or an attached API silent (no message,
pings included, every 0.2 s) for ``SILENT_FACTOR`` times that (it hangs), makes the controller
stop the axes.  The cycle, and with it the drive's heartbeat, runs on whether a client is
attached or not, so the drive's own watchdog never fires because the API went away.

:func:`run_controller` is the process's entry point (``xymount controller``).
"""

from __future__ import annotations

import asyncio
import logging
import os
import signal
import time
from pathlib import Path

from service.control import messages as m
from service.control.ipc import FrameDecoder, encode
from service.control.states import State
from service.errors import BadFrameError, StateError, XymountError

log = logging.getLogger(__name__)

SNAPSHOT_EVERY_CYCLES = 2
SUMMARY_INTERVAL_S = 0.5  # how often the cycle statistics (percentiles) are recomputed
MAX_UNREAD_BYTES = 256 * 1024  # snapshots are dropped while the client leaves this much unread
SILENT_FACTOR = 5.0  # an attached but silent API is lost after this many times cycle.client_loss_s

_COUNTERS = ("cycles", "missed_ticks", "overruns", "link_errors", "stale_readings", "extrapolated_readings",
             "model_swaps")

HANDLERS: dict[type, object] = {}


def handles(command_type: type):
    """Register ``async def handler(server, command) -> result`` for one command dataclass."""
    def register(fn):
        HANDLERS[command_type] = fn
        return fn
    return register


@handles(m.SlewLB)
async def _slew_lb(server, c: m.SlewLB):
    return await server.controller.slew_lb(c.l_deg, c.b_deg)


@handles(m.SlewAzEl)
async def _slew_azel(server, c: m.SlewAzEl):
    return await server.controller.slew_azel(c.az_deg, c.el_deg)


@handles(m.Track)
async def _track(server, c: m.Track):
    return await server.controller.track(c.ra_deg, c.dec_deg, name=c.name, pm_ra_mas_yr=c.pm_ra_mas_yr,
                                         pm_dec_mas_yr=c.pm_dec_mas_yr, parallax_mas=c.parallax_mas,
                                         rv_km_s=c.rv_km_s)


@handles(m.TrackSatellite)
async def _track_satellite(server, c: m.TrackSatellite):
    return await server.controller.track_satellite(c.line1, c.line2, name=c.name)


@handles(m.TrackBody)
async def _track_body(server, c: m.TrackBody):
    return await server.controller.track_body(c.body)


@handles(m.Park)
async def _park(server, c: m.Park):
    return await server.controller.park()


@handles(m.Unpark)
async def _unpark(server, c: m.Unpark):
    return await server.controller.unpark()


@handles(m.SetParked)
async def _set_parked(server, c: m.SetParked):
    controller = server.controller
    if controller.sm.state is State.IDLE and controller.target is None:
        controller.sm.go(State.PARKED, c.reason, controller.cycle_index)
    return {"state": controller.sm.state.value}


@handles(m.SetParkPosition)
async def _set_park_position(server, c: m.SetParkPosition):
    return await server.controller.set_park_position(c.l_deg, c.b_deg, configured=c.configured)


@handles(m.Guide)
async def _guide(server, c: m.Guide):
    return await server.controller.guide(c.direction, c.duration_ms, rate_arcsec_s=c.rate_arcsec_s)


@handles(m.SetSkyOffset)
async def _sky_offset(server, c: m.SetSkyOffset):
    return await server.controller.set_sky_offset(**c.values)


@handles(m.MoveAxis)
async def _move_axis(server, c: m.MoveAxis):
    return await server.controller.move_axis(c.axis, c.rate_deg_s)


@handles(m.SetEnvironment)
async def _environment(server, c: m.SetEnvironment):
    return await server.controller.set_environment(**c.weather)


@handles(m.SetOffset)
async def _offset(server, c: m.SetOffset):
    return await server.controller.set_offset(c.dl_arcsec, c.db_arcsec)


@handles(m.Stop)
async def _stop(server, c: m.Stop):
    return await server.controller.stop(c.reason)


@handles(m.Reset)
async def _reset(server, c: m.Reset):
    return await server.controller.reset()


@handles(m.SetModel)
async def _set_model(server, c: m.SetModel):
    model = None
    if c.model_json is not None:
        from service.pointing.model import PointingModel

        model = PointingModel.from_json(c.model_json, f"model {c.model_id}")
    return await server.controller.set_model(model, c.model_id, c.name)


@handles(m.MeasureStar)
async def _measure(server, c: m.MeasureStar):
    return await server.controller.measure_star(camera=c.camera, target_name=c.target_name)


@handles(m.Shutdown)
async def _shutdown(server, c: m.Shutdown):
    server.shutdown.set()
    return {"message": "the controller is shutting down"}


class ControllerServer:
    """Serves one :class:`~service.control.cycle.Controller` on a Unix socket."""

    def __init__(self, controller, path: str | os.PathLike, *, info: dict | None = None) -> None:
        self.controller = controller
        self.path = Path(path)
        self.client_loss_s = controller.config.cycle.client_loss_s
        self.info = {"pid": os.getpid(), "rate_hz": controller.rate_hz, "period_s": controller.period_s,
                     "has_star_camera": controller.has_star_camera, "started_unix_s": time.time(),
                     "client_losses": 0, "clients_attached": 0} | (info or {})
        self.shutdown = asyncio.Event()
        self._server: asyncio.AbstractServer | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._client_name = None
        self._last_heard_mono = time.monotonic()
        self._seq = 0
        self._cycles_since = 0
        self._lateness: list[float] = []
        self._work: list[float] = []
        self._late: list[tuple[float, float, int]] = []  # (due, lateness, missed ticks)
        self._summary: dict | None = None
        self._summary_mono = -1.0
        self._tasks: set[asyncio.Task] = set()
        self._stage_counts: dict[str, int] = {}

    # --- life cycle ---------------------------------------------------------------------------
    async def start(self) -> "ControllerServer":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(self.path.parent, 0o700)  # only the service's user may connect
        if self.path.exists() or self.path.is_symlink():
            self.path.unlink()  # a socket left by a controller that died (serve checked none answers)
        self._server = await asyncio.start_unix_server(self._serve_client, path=str(self.path))
        os.chmod(self.path, 0o600)
        self.controller.on_cycle = self._after_cycle
        return self

    async def close(self) -> None:
        self.controller.on_cycle = None
        if self._server is not None:
            self._server.close()
            self._server = None
        if self._writer is not None:
            self._writer.close()
            self._writer = None
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)
        try:
            self.path.unlink()
        except OSError:
            pass

    # --- the connection -----------------------------------------------------------------------
    async def _serve_client(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._writer is not None:
            log.warning("a new client attached: dropping the previous one (%s)", self._client_name)
            self._writer.close()
        self._writer = writer
        self._last_heard_mono = time.monotonic()
        decoder = FrameDecoder()
        try:
            while True:
                data = await reader.read(65536)
                if not data:
                    break
                self._last_heard_mono = time.monotonic()
                for message in decoder.feed(data):
                    self._dispatch(message, writer)
        except BadFrameError as exc:
            log.error("dropping the client: %s", exc)
        except (ConnectionError, OSError):
            pass
        finally:
            if self._writer is writer:
                self._writer = None
                self._last_heard_mono = time.monotonic()
                log.warning("the API process (%s) detached; the cycle runs on", self._client_name)
            writer.close()

    def _dispatch(self, message, writer: asyncio.StreamWriter) -> None:
        if isinstance(message, m.Request) and isinstance(message.command, m.Ping):
            return
        if isinstance(message, m.Hello):
            self._client_name = f"{message.client} (pid {message.pid})"
            self.info["clients_attached"] += 1
            log.info("the API process attached: %s", self._client_name)
            self._send(writer, m.Welcome(os.getpid(), self._snapshot()))
            return
        if not isinstance(message, m.Request):
            log.error("ignoring a message that is not a request: %s", type(message).__name__)
            return
        task = asyncio.get_running_loop().create_task(self._handle(message, writer, time.monotonic()))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _handle(self, request: m.Request, writer, received_mono_s: float) -> None:
        handler = HANDLERS.get(type(request.command))
        result = error = None
        try:
            if handler is None:
                raise StateError(f"the controller does not know the command {type(request.command).__name__}")
            result = await handler(self, request.command)
        except asyncio.CancelledError:
            raise
        except XymountError as exc:
            error = m.ErrorInfo(type(exc).__name__, str(exc))
        except Exception as exc:  # noqa: BLE001 - a bug answers the caller; the controller goes on
            log.exception("internal error handling %s", type(request.command).__name__)
            error = m.ErrorInfo("StateError", f"internal error in the controller: {type(exc).__name__}: {exc}")
        self._send(writer, m.Reply(request.id, result, error, self._snapshot(), received_mono_s, time.monotonic()))

    def _send(self, writer: asyncio.StreamWriter | None, message) -> None:
        if writer is None or writer.is_closing():
            return
        try:
            writer.write(encode(message))
        except (ConnectionError, OSError, RuntimeError):
            pass

    # --- after every cycle --------------------------------------------------------------------
    def _after_cycle(self, tick, work_s: float) -> None:
        lateness_s = tick.lateness_s
        self._lateness.append(lateness_s)
        if lateness_s > m.LATE_CYCLE_S or tick.missed:
            self._late.append((tick.deadline_s, lateness_s, tick.missed))
        self._work.append(work_s)
        self._cycles_since += 1
        now = time.monotonic()
        self._watch_client(now)
        if self._cycles_since < SNAPSHOT_EVERY_CYCLES:
            return
        writer = self._writer
        if writer is None or writer.is_closing() or writer.transport.get_write_buffer_size() > MAX_UNREAD_BYTES:
            if len(self._lateness) > 1000:  # nobody reads: keep only recent samples
                del self._lateness[:-100], self._work[:-100]
                del self._late[:-100]
            return
        self._send(writer, self._snapshot(now))

    def _watch_client(self, now: float) -> None:
        controller = self.controller
        if controller.sm.state not in (State.SLEWING, State.TRACKING):
            return
        silent = now - self._last_heard_mono
        # A closed connection is a dead API; an open but silent one is more likely an API that
        # a busy machine has not run for a while, so it gets SILENT_FACTOR times longer.
        limit = self.client_loss_s if self._writer is None else SILENT_FACTOR * self.client_loss_s
        if silent < limit:
            return
        why = "no API process is attached" if self._writer is None else "the API process has been silent"
        reason = f"client lost: {why} for {silent:.2f} s (cycle.client_loss_s = {self.client_loss_s:g})"
        log.error("stopping the axes: %s", reason)
        self.info["client_losses"] += 1
        controller.request_stop_now(reason)

    def _snapshot(self, now: float | None = None) -> m.Snapshot:
        now = time.monotonic() if now is None else now
        controller = self.controller
        if self._summary is None or now - self._summary_mono >= SUMMARY_INTERVAL_S:
            self._summary = controller.metrics.summary(controller.rate_hz)
            self._summary_mono = now
        self._seq += 1
        lateness, work, late = tuple(self._lateness), tuple(self._work), tuple(self._late)
        self._lateness.clear()
        self._work.clear()
        self._late.clear()
        self._cycles_since = 0
        ts = controller.time_source
        info = self.info | {"time_source": {"name": ts.name, "epoch_unix_s": getattr(ts, "epoch_unix_s", None)},
                            "client": self._client_name}
        stages = {}
        for name, ring in controller.metrics.stages.items():
            if name != "total":
                stages[name] = _recent(ring, ring.count - self._stage_counts.get(name, ring.count))
                self._stage_counts[name] = ring.count
        # The percentiles are recomputed every SUMMARY_INTERVAL_S; the counters are always current.
        metrics = controller.metrics
        cycle = self._summary | {name: getattr(metrics, name) for name in _COUNTERS}
        return m.Snapshot(self._seq, controller.snapshot(cycle, now), info, encoder=controller.encoder,
                          lateness_s=lateness, cycle_s=work, stages_s=stages, mono_s=now, late_cycles=late)


def _recent(ring, k: int) -> tuple:
    """The last ``k`` values a metrics Ring recorded (fewer if it holds fewer)."""
    k = min(k, ring.n)
    if k <= 0:
        return ()
    size = ring.data.shape[0]
    return tuple(float(ring.data[(ring.i - j) % size]) for j in range(k, 0, -1))


# --- the process ------------------------------------------------------------------------------------
async def serve_controller(controller, path, *, info: dict | None = None, ready=None,
                           stop: asyncio.Event | None = None) -> None:
    """Run ``controller`` and its server until a Shutdown message, SIGTERM/SIGINT or ``stop``."""
    server = ControllerServer(controller, path, info=info)
    await controller.start()
    try:
        await server.start()
        if ready is not None:
            ready(server)
        waiters = [asyncio.ensure_future(server.shutdown.wait())]
        if stop is not None:
            waiters.append(asyncio.ensure_future(stop.wait()))
        try:
            await asyncio.wait(waiters, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for w in waiters:
                w.cancel()
    finally:
        await server.close()
        await controller.close()


async def _main(config, socket_path: str, *, device_clock: bool, epoch_unix_s: float | None,
                speed: float) -> None:
    from drivers import open_mount
    from service.control.cycle import Controller, DeviceClockTime, WallClockTime
    from service.control.scheduling import tune_process

    mount = open_mount(config.link.driver_options())
    time_source = DeviceClockTime(epoch_unix_s, speed) if device_clock else WallClockTime()
    # The controller reads the IERS table as it is made: before the link is up, since once the
    # device's watchdog is armed the cycle must start promptly.
    controller = Controller(mount, config, time_source=time_source)
    # Everything the cycle needs is imported by now: tune the process (a collection, locking the
    # memory: tens of milliseconds) before the link is up and the drive's watchdog armed.
    import service.pointing.model  # noqa: F401 - SetModel needs it; import it before gc.freeze
    tuning = tune_process(config.cycle)
    tuning["spin_us"] = round(controller.early_wake_s * 1e6, 1)
    try:
        await mount.connect()
        setter = getattr(mount, "set_watchdog_timeout", None)
        if setter is not None and config.link.watchdog_timeout_s > 0:
            await setter(config.link.watchdog_timeout_s)
    except XymountError as exc:
        log.error("cannot connect to the mount (%s): %s; the cycle starts in FAULT", config.link.url, exc)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def ready(server) -> None:
        print(f"controller: ready on {server.path} (pid {os.getpid()}, {controller.rate_hz:g} Hz, "
              f"link {config.link.url})", flush=True)

    try:
        await serve_controller(controller, socket_path, stop=stop, ready=ready,
                               info={"link_url": config.link.url, "process": tuning})
    finally:
        try:
            await mount.close()
        except (XymountError, OSError):
            pass


def run_controller(config, socket_path: str, *, device_clock: bool = False,
                   epoch_unix_s: float | None = None, speed: float = 1.0) -> None:
    """The controller process's entry point: run until SIGTERM, SIGINT or a Shutdown message."""
    try:
        import uvloop  # a faster event loop: less of each period goes to the loop itself

        runner = uvloop.run if os.environ.get("XYMOUNT_NO_UVLOOP") is None else asyncio.run
    except ImportError:  # pragma: no cover - uvloop is a dependency; plain asyncio works too
        runner = asyncio.run
    runner(_main(config, socket_path, device_clock=device_clock, epoch_unix_s=epoch_unix_s, speed=speed))
