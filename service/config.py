"""The service's one configuration file: site, axes, limits, link, cycle, server, storage.

A JSON file (``docs/example-config.json``, documented key by key in ``docs/configuration.md``)
validated with pydantic when it is read, once, at start-up; the resulting :class:`ServiceConfig`
is immutable and injected into the parts that need it.  Unknown keys are refused (a typo must
not silently give a different mount), and every message names the key that is wrong.

The bearer token is looked up in this order: the ``XYMOUNT_TOKEN`` environment variable, then
the ``token`` key of the file.  ``xymount serve --simulator`` generates one when neither is set.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from service.errors import ConfigError

TOKEN_ENV = "XYMOUNT_TOKEN"
LINK_SCHEMES = ("modbus-tcp", "modbus-rtu", "serial", "serial-tcp")


#: A CPU number as Linux counts them (``os.sched_setaffinity``).
CpuNumber = Annotated[int, Field(ge=0, le=1023)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class SiteConfig(_Strict):
    """Where the mount stands, and the air it looks through (for refraction)."""

    latitude_deg: float = Field(ge=-90.0, le=90.0, description="geodetic latitude, north positive")
    longitude_deg: float = Field(ge=-180.0, le=180.0, description="longitude, east positive")
    height_m: float = Field(default=0.0, ge=-500.0, le=10000.0, description="height above the ellipsoid")
    pressure_hpa: float | None = Field(
        default=None, ge=0.0, le=1200.0,
        description="air pressure; default: the standard atmosphere at height_m; 0 switches refraction off")
    temperature_c: float = Field(default=10.0, ge=-80.0, le=60.0)
    relative_humidity: float = Field(default=0.5, ge=0.0, le=1.0)
    wavelength_um: float = Field(default=0.55, gt=0.1, le=1.0e6)
    dut1_s: float | None = Field(
        default=None, ge=-0.9, le=0.9,
        description="UT1 - UTC in seconds; set, it and polar_motion_* override the IERS table of astropy-iers-data (used when unset)")
    polar_motion_x_arcsec: float = Field(default=0.0, ge=-1.0, le=1.0)
    polar_motion_y_arcsec: float = Field(default=0.0, ge=-1.0, le=1.0)

    def effective_pressure_hpa(self) -> float:
        if self.pressure_hpa is not None:
            return self.pressure_hpa
        # The standard atmosphere (scale height 8.4 km): close enough for an apparent place.
        return 1013.25 * math.exp(-self.height_m / 8400.0)


class AxisConfig(_Strict):
    """Travel and the servo limits the service respects (inside the drive's own)."""

    min_deg: float
    max_deg: float
    max_rate_deg_s: float = Field(default=3.0, gt=0.0, le=100.0)
    max_accel_deg_s2: float = Field(default=1.5, gt=0.0, le=1000.0)

    @model_validator(mode="after")
    def _ordered(self) -> "AxisConfig":
        if not self.min_deg < self.max_deg:
            raise ValueError(f"min_deg ({self.min_deg}) must be below max_deg ({self.max_deg})")
        return self


class AxesConfig(_Strict):
    L: AxisConfig = AxisConfig(min_deg=-95.0, max_deg=95.0)
    B: AxisConfig = AxisConfig(min_deg=-85.0, max_deg=85.0)

    @model_validator(mode="after")
    def _ranges(self) -> "AxesConfig":
        if self.L.min_deg < -180.0 or self.L.max_deg > 180.0:
            raise ValueError("axes.L travel must lie within [-180, 180] degrees")
        if self.B.min_deg < -90.0 or self.B.max_deg > 90.0:
            raise ValueError("axes.B travel must lie within [-90, 90] degrees")
        return self


class LimitsConfig(_Strict):
    """Sky limits, checked on the true (model-free) position of every target, every cycle.

    Which apply depends on the mount kind (docs/tracking.md): the horizon (one elevation, raised
    where ``horizon_mask`` says) and the Sun for every mount; the keyhole at the horizon along
    the primary axis for X-Y mounts; the zenith blind spot for alt-az mounts (their cable wrap
    is the travel of axis L); the hour-angle limits and the pole for equatorial mounts.
    """

    keyhole_deg: float = Field(
        default=5.0, ge=0.0, le=45.0,
        description="X-Y mounts: refuse targets within this many degrees of B = +-90 (the keyhole, at the horizon "
                    "along the primary axis)")
    horizon_deg: float = Field(default=5.0, ge=-5.0, le=80.0, description="lowest elevation allowed")
    horizon_mask: list[tuple[float, float]] = Field(
        default_factory=list, max_length=720,
        description="(azimuth_deg, elevation_deg) points of the local horizon (trees, buildings), interpolated "
                    "linearly in azimuth; the limit is the higher of this and horizon_deg")
    zenith_blind_deg: float = Field(
        default=1.0, ge=0.0, le=30.0,
        description="alt-az mounts: refuse targets within this many degrees of the zenith, where the azimuth "
                    "rate diverges")
    hour_angle_limit_deg: float = Field(
        default=95.0, gt=0.0, le=180.0, description="equatorial mounts: the largest |hour angle| allowed")
    pole_deg: float = Field(
        default=1.0, ge=0.0, le=30.0,
        description="equatorial mounts: refuse targets within this many degrees of the celestial pole")
    sun_avoidance_deg: float = Field(
        default=30.0, ge=0.0, le=90.0,
        description="no slew, track or calibration star whose path passes within this angle of the Sun")
    solar_filter: bool = Field(
        default=False, description="a full-aperture solar filter is fitted: the Sun rule is off")

    @model_validator(mode="after")
    def _mask(self) -> "LimitsConfig":
        for az, el in self.horizon_mask:
            if not (math.isfinite(az) and math.isfinite(el) and 0.0 <= az <= 360.0 and -5.0 <= el <= 90.0):
                raise ValueError(f"horizon_mask point ({az}, {el}) must have azimuth in [0, 360] and elevation in "
                                 "[-5, 90] degrees")
        return self


class TrackingConfig(_Strict):
    """Moving targets: satellites, guiding, parking."""

    max_tle_age_days: float = Field(default=30.0, gt=0.0, le=3650.0,
                                    description="refuse orbital elements older (or newer) than this")
    rise_lookahead_s: float = Field(default=7200.0, ge=0.0, le=86400.0,
                                    description="a satellite below the limits now is awaited at its rise point if "
                                                "it rises within this time")
    guide_rate_arcsec_s: float = Field(default=7.52, gt=0.0, le=3600.0,
                                       description="the rate of a guide pulse (default half the sidereal rate)")
    park_l_deg: float | None = Field(default=None, description="park position, axis L (default: see docs/tracking.md)")
    park_b_deg: float | None = Field(default=None, description="park position, axis B")


class LinkConfig(_Strict):
    """The link to the drive electronics (the drivers' URL forms, see ``drivers.open_mount``).

    ``url`` forms: ``modbus-tcp://HOST:PORT``, ``modbus-rtu:///dev/ttyUSB0?baudrate=115200``,
    ``serial:///dev/ttyUSB0?baudrate=115200``, ``serial-tcp://HOST:PORT``.  The cycle cannot
    wait: a request that is not answered within ``timeout_s`` is not retried (``retries`` = 0)
    and the cycle declares FAULT after ``cycle.fault_after_cycles`` periods without a reading.
    """

    url: str = "modbus-tcp://127.0.0.1:5020"
    timeout_s: float = Field(default=0.02, gt=0.0, le=10.0, description="for one reply")
    retries: int = Field(default=0, ge=0, le=5, description="extra attempts of a failed request")
    connect_timeout_s: float = Field(default=1.0, gt=0.0, le=60.0)
    exchange: Literal["auto", "off"] = Field(
        default="auto",
        description="auto: each cycle is one transaction (Modbus function 23, the CYC line) where the device "
                    "offers it; off: a separate read, command and heartbeat")
    watchdog_timeout_s: float = Field(
        default=0.5, ge=0.0, le=65.0,
        description="the device stops the axes when it hears nothing for this long (set at connect; 0 = off)")

    @model_validator(mode="after")
    def _scheme(self) -> "LinkConfig":
        scheme, sep, _ = self.url.partition("://")
        if not sep or scheme not in LINK_SCHEMES:
            raise ValueError(f"link.url {self.url!r} must start with one of "
                             + ", ".join(f"{s}://" for s in LINK_SCHEMES))
        return self

    def driver_options(self) -> dict:
        """The mapping ``drivers.open_mount`` takes."""
        return {"url": self.url, "timeout_s": self.timeout_s, "retries": self.retries,
                "connect_timeout_s": self.connect_timeout_s, "exchange": self.exchange}


class CycleConfig(_Strict):
    rate_hz: float = Field(default=100.0, ge=1.0, le=1000.0)
    fault_after_cycles: int = Field(
        default=3, ge=1, le=3,
        description="consecutive cycles without a fresh encoder reading before FAULT (at most 3)")
    heartbeat_interval_s: float = Field(default=0.1, gt=0.0, le=10.0)
    settle_arcsec: float = Field(default=1.0, gt=0.0, le=3600.0,
                                 description="a slew has arrived when the encoders are this close to the command")
    settle_cycles: int = Field(default=5, ge=1, le=10000)
    realtime_priority: int = Field(
        default=0, ge=0, le=99,
        description="0: ordinary scheduling; 1-99: run the service's event loop (and so the cycle) under "
                    "the Linux SCHED_FIFO real-time policy at this priority, so other processes cannot delay "
                    "a tick (needs root or CAP_SYS_NICE; without it the service warns and runs normally)")
    nice: int | None = Field(
        default=-10, ge=-20, le=19,
        description="under ordinary scheduling, run the controller process at this nice value: at -10 a woken "
                    "cycle preempts a busy process on its CPU at once instead of at the scheduler's next tick "
                    "(up to 4 ms later); it takes no more CPU time than before (needs root, CAP_SYS_NICE or a "
                    "nice limit such as 'ulimit -e 30'; refused, the controller warns and keeps its nice "
                    "value; none: leave it).  "
                    "Under real-time scheduling it does nothing")
    slice_us: float | None = Field(
        default=100.0, ge=100.0, le=100000.0,
        description="ask the Linux fair scheduler (EEVDF) for time slices this short for the controller, so "
                    "its timer wake-ups run ahead of busy processes (no privilege needed, its CPU share is "
                    "unchanged; none: the kernel's default slice)")
    spin_us: float = Field(
        default=0.0, ge=0.0, le=2500.0,
        description="wake this long before each tick and poll the clock up to it, so the cost of waking an "
                    "idle CPU (large in a virtual machine) is paid before the tick; costs this much CPU time "
                    "per period, and a quarter of the period at most is used.  0 (the default): wake at the "
                    "tick; it helps a machine that does little else, and under load it can hurt "
                    "(measured: docs/service.md)")
    cpu_wakeup_latency_us: int | None = Field(
        default=None, ge=0, le=1000000,
        description="hold every CPU to this wake-up latency while the controller runs (PM QoS, "
                    "/dev/cpu_dma_latency; 0: idle CPUs poll instead of sleeping, which costs power); "
                    "none: leave the CPUs' idle states alone.  Needs root; refused, the controller warns")
    cpu: CpuNumber | Literal["auto"] | None = Field(
        default="auto",
        description="pin the controller process to this CPU.  auto (the default): the highest-numbered CPU "
                    "the service may use, on a machine with two or more (none on one), so that the analysis "
                    "workers can be kept off it (api.analysis_cpus); under real-time scheduling auto leaves "
                    "the controller on any CPU; none: any CPU.  The API process is not pinned")
    lock_memory: bool = Field(
        default=True,
        description="lock the controller process's memory (mlockall) so no page of it is swapped out "
                    "(needs CAP_IPC_LOCK or a large 'ulimit -l'; refused, the controller warns and carries on)")
    client_loss_s: float = Field(
        default=1.0, gt=0.0, le=60.0,
        description="the controller stops moving axes when it has heard nothing from the API process for this "
                    "long (the API died or hangs); it keeps sending the drive its heartbeat meanwhile")


class ServerConfig(_Strict):
    host: str = "127.0.0.1"
    port: int = Field(default=8000, ge=0, le=65535, description="0 lets the OS choose a free port")
    cors_origins: list[str] = Field(
        default_factory=list, max_length=50,
        description="other origins whose web pages may call the API (e.g. 'http://tablet.local:8080'); "
                    "empty: only the pages the service serves itself")


class ApiConfig(_Strict):
    """Limits of the REST API (every route gets them: docs/service.md, "Limits")."""

    max_body_bytes: int = Field(default=6 * 1024 * 1024, ge=1024, le=256 * 1024 * 1024,
                                description="largest request body; a larger one is answered 413 unread")
    max_json_depth: int = Field(default=32, ge=4, le=200, description="deepest nesting of a JSON body")
    max_concurrent_analyses: int = Field(default=2, ge=1, le=64,
                                         description="fits, suggestions, diagnoses at once; beyond: 429")
    nice: int = Field(
        default=0, ge=0, le=19,
        description="nice value of the API process, set once it has started the controller and the drive: "
                    "above 0 the command cycle gets the CPU first when both want it, and the API less "
                    "beside other busy processes (docs/service.md)")
    analysis_workers: int = Field(
        default=1, ge=0, le=64,
        description="processes that run fits, suggestions and diagnoses beside the API's event loop; 0 runs "
                    "them in threads of the API process (docs/service.md)")
    analysis_nice: int = Field(
        default=0, ge=0, le=19,
        description="nice value of the analysis processes (0-19); the runs of docs/service.md found the "
                    "cycle later with 10 or 19 than with 0, so the default leaves them ordinary")
    analysis_cpus: Annotated[list[CpuNumber], Field(min_length=1, max_length=1024)] | Literal["auto"] | None = Field(
        default="auto",
        description="CPUs the analysis worker processes may run on.  auto (the default): every CPU the "
                    "service may use but the controller's (cycle.cpu as auto picks it, even under real "
                    "time), when one is left; a list of CPU "
                    "numbers; none: any CPU.  A fit is pure computation that the kernel does not preempt "
                    "for a woken controller until its time slice ends (docs/service.md, measured)")
    analysis_blas_threads: int = Field(
        default=1, ge=1, le=256,
        description="threads the linear algebra library may use for one fit or diagnosis; 1 leaves the "
                    "other cores to the command cycle and the drive link (docs/service.md)")
    analysis_retry_after_s: float = Field(default=5.0, ge=1.0, le=3600.0,
                                          description="the Retry-After of a 429 for a busy analysis")
    auth_failures_per_minute: int = Field(default=30, ge=1, le=100000,
                                          description="refused calls per client and minute before 429")


class AuditConfig(_Strict):
    """Retention of the audit log."""

    max_rows: int = Field(default=100_000, ge=100, le=100_000_000, description="keep at most this many rows")
    max_age_days: float = Field(default=365.0, gt=0.0, le=36500.0, description="drop rows older than this")


LOOPBACK_HOSTS = ("127.0.0.1", "::1", "localhost")


class AlpacaConfig(_Strict):
    """The ASCOM Alpaca Telescope server (docs/alpaca.md): its own HTTP port and UDP discovery."""

    enabled: bool = True
    host: str = Field(default="127.0.0.1", description="bind address; loopback unless set explicitly")
    port: int = Field(default=11111, ge=0, le=65535, description="0 lets the OS choose a free port")
    discovery_port: int = Field(default=32227, ge=0, le=65535,
                                description="UDP port answering 'alpacadiscovery1' (32227 is the standard one; 0 = free port)")
    discovery: bool = True
    username: str | None = Field(default=None, min_length=1, description="HTTP Basic auth user (with password)")
    password: str | None = Field(default=None, min_length=8, description="HTTP Basic auth password")
    allow_anonymous_network: bool = Field(
        default=False, description="allow a non-loopback host without Basic auth (anyone on the network can move the mount)")
    device_name: str = "xymount X-Y mount"

    @model_validator(mode="after")
    def _access(self) -> "AlpacaConfig":
        if (self.username is None) != (self.password is None):
            raise ValueError("username and password go together (HTTP Basic auth)")
        if self.host not in LOOPBACK_HOSTS and self.username is None and not self.allow_anonymous_network:
            raise ValueError(f"host {self.host!r} is not loopback: set username and password (HTTP Basic auth), "
                             "or allow_anonymous_network: true if anyone on that network may move the mount")
        return self


class IndiConfig(_Strict):
    """The INDI telescope driver (docs/indi.md).  INDI has no authentication: keep it on loopback
    or on a trusted network."""

    enabled: bool = True
    host: str = Field(default="127.0.0.1", description="bind address; loopback unless set explicitly")
    port: int = Field(default=7624, ge=0, le=65535, description="0 lets the OS choose a free port")
    allow_network: bool = Field(default=False,
                                description="needed with a non-loopback host: INDI has no authentication")
    device_name: str = Field(default="xymount", min_length=1, pattern=r"^[\x20-\x7e]+$")

    @model_validator(mode="after")
    def _access(self) -> "IndiConfig":
        if self.host not in LOOPBACK_HOSTS and not self.allow_network:
            raise ValueError(f"host {self.host!r} is not loopback: INDI has no authentication, so binding it to a "
                             "network needs allow_network: true")
        return self


class ServiceConfig(_Strict):
    """The whole configuration.  Only ``site`` is required."""

    site: SiteConfig
    mount: Literal["xy", "xy-ew", "altaz", "equatorial"] = "xy"
    axes: AxesConfig = AxesConfig()
    limits: LimitsConfig = LimitsConfig()
    tracking: TrackingConfig = TrackingConfig()
    link: LinkConfig = LinkConfig()
    cycle: CycleConfig = CycleConfig()
    server: ServerConfig = ServerConfig()
    api: ApiConfig = ApiConfig()
    audit: AuditConfig = AuditConfig()
    alpaca: AlpacaConfig = AlpacaConfig()
    indi: IndiConfig = IndiConfig()
    data_dir: str = "xymount-data"
    token: str | None = Field(default=None, min_length=16,
                              description="bearer token for mutating calls (XYMOUNT_TOKEN overrides it)")
    comment: str | None = None

    @model_validator(mode="before")
    @classmethod
    def _axes_for_the_mount(cls, data):
        """Without an ``axes`` section, the travel of the mount kind (docs/tracking.md)."""
        if isinstance(data, dict) and "axes" not in data and data.get("mount") in DEFAULT_AXES:
            data = {**data, "axes": DEFAULT_AXES[data["mount"]]}
        return data

    def park_position(self) -> tuple[float, float]:
        """The configured park position, or the kind's default (the zenith; the pole for equatorial)."""
        t = self.tracking
        default = {"equatorial": (0.0, 89.0 if self.site.latitude_deg >= 0 else -89.0),
                   "altaz": (0.0, 89.0)}.get(self.mount, (0.0, 0.0))
        return (t.park_l_deg if t.park_l_deg is not None else default[0],
                t.park_b_deg if t.park_b_deg is not None else default[1])

    def resolved_token(self) -> str | None:
        env = os.environ.get(TOKEN_ENV)
        if env:
            if len(env) < 16:
                raise ConfigError(f"{TOKEN_ENV} is too short: use at least 16 characters")
            return env
        return self.token

    def with_changes(self, **changes) -> "ServiceConfig":
        """A copy with some top-level sections replaced (validated again)."""
        data = self.model_dump()
        for key, value in changes.items():
            data[key] = value.model_dump() if isinstance(value, BaseModel) else value
        return config_from_dict(data)


#: The axis travel of each mount kind when the configuration has no ``axes`` section.  Alt-az: L is
#: TPOINT's azimuth (180 deg minus the azimuth from north), so the cable wrap stops 5 deg short of
#: north on either side; B is the elevation.  Equatorial: L the hour angle, B the declination.
DEFAULT_AXES = {
    "xy-ew": {"L": {"min_deg": -95.0, "max_deg": 95.0}, "B": {"min_deg": -85.0, "max_deg": 85.0}},
    "altaz": {"L": {"min_deg": -175.0, "max_deg": 175.0}, "B": {"min_deg": -1.0, "max_deg": 90.0}},
    "equatorial": {"L": {"min_deg": -120.0, "max_deg": 120.0}, "B": {"min_deg": -90.0, "max_deg": 90.0}},
}

#: The site used by ``serve --simulator`` when no configuration file is given.
SIMULATOR_SITE = {"latitude_deg": 43.82, "longitude_deg": 125.28, "height_m": 250.0}


def config_from_dict(data: dict, source: str = "configuration") -> ServiceConfig:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: the configuration must be a JSON object")
    try:
        return ServiceConfig.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(f"{source}: {describe_validation_error(exc)}") from None


def load_config(path: str | os.PathLike) -> ServiceConfig:
    """Read and validate a configuration file (JSON)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read the configuration file {path}: {exc.strerror or exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc
    return config_from_dict(data, str(path))


def describe_validation_error(exc: ValidationError) -> str:
    """pydantic's errors as one plain sentence per problem, each naming its key."""
    parts = []
    for err in exc.errors():
        where = ".".join(str(p) for p in err.get("loc", ())) or "value"
        message = err.get("msg", "invalid")
        if err.get("type") == "extra_forbidden":
            message = "unknown key (check the spelling against docs/configuration.md)"
        elif err.get("type") == "missing":
            message = "required but missing"
        message = message.removeprefix("Value error, ")
        parts.append(f"{where}: {message}")
    return "; ".join(parts)
