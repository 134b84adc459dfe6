"""The messages between the API process and the controller process: small frozen dataclasses.

A command is one dataclass (``Stop(reason)``, ``Track(ra_deg, dec_deg, ...)``); the API side
sends it in a :class:`Request` with an id, and the controller answers with a :class:`Reply` of
the same id, carrying the result or an :class:`ErrorInfo`, and the status snapshot taken right
after the command took effect (so a caller that sees the reply also sees its effect).  Between
commands the controller pushes a :class:`Snapshot` every few cycles; the API serves
``GET /status`` from the latest one and never waits for the cycle.

Adding a command: define its dataclass here, write its handler in
:mod:`service.control.server` (``@handles(MyCommand)``), and give the API-side client
(:mod:`service.control.client`) a method that sends it.  docs/service.md walks through it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

PROTOCOL_VERSION = 1


# --- commands (API -> controller) -----------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Hello:
    """The first message of a connection: who attaches (the controller logs it)."""

    client: str
    pid: int
    protocol: int = PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class Ping:
    """Sent by the API every ``PING_INTERVAL_S``: the controller's client-loss watch hears it."""


@dataclass(frozen=True, slots=True)
class SlewLB:
    l_deg: float
    b_deg: float


@dataclass(frozen=True, slots=True)
class SlewAzEl:
    az_deg: float
    el_deg: float


@dataclass(frozen=True, slots=True)
class Track:
    """Track a star at J2000 (ICRS) coordinates, with its space motion."""

    ra_deg: float
    dec_deg: float
    name: str = ""
    pm_ra_mas_yr: float = 0.0
    pm_dec_mas_yr: float = 0.0
    parallax_mas: float = 0.0
    rv_km_s: float = 0.0


@dataclass(frozen=True, slots=True)
class TrackSatellite:
    """Track a satellite from its two-line elements (or wait at its rise point)."""

    line1: str
    line2: str
    name: str = ""


@dataclass(frozen=True, slots=True)
class TrackBody:
    """Track the Sun, the Moon or a planet."""

    body: str


@dataclass(frozen=True, slots=True)
class Park:
    pass


@dataclass(frozen=True, slots=True)
class Unpark:
    pass


@dataclass(frozen=True, slots=True)
class SetParked:
    """Mark an idle mount as parked (the store remembers it parked, and the controller is new)."""

    reason: str


@dataclass(frozen=True, slots=True)
class SetParkPosition:
    """Set the park position: to (l_deg, b_deg), or with neither to where the axes are now."""

    l_deg: float | None = None
    b_deg: float | None = None
    configured: bool = False  # True: back to the configured park position


@dataclass(frozen=True, slots=True)
class Guide:
    direction: str
    duration_ms: float
    rate_arcsec_s: float | None = None  # None: the configured guide rate


@dataclass(frozen=True, slots=True)
class SetSkyOffset:
    """Offsets on the sky and drifts (the keys of Controller.set_sky_offset)."""

    values: dict


@dataclass(frozen=True, slots=True)
class MoveAxis:
    axis: str
    rate_deg_s: float


@dataclass(frozen=True, slots=True)
class SetEnvironment:
    """Weather for refraction: pressure_hpa, temperature_c, relative_humidity (those given)."""

    weather: dict


@dataclass(frozen=True, slots=True)
class SetOffset:
    dl_arcsec: float
    db_arcsec: float


@dataclass(frozen=True, slots=True)
class Stop:
    reason: str = "stop requested"


@dataclass(frozen=True, slots=True)
class Reset:
    pass


@dataclass(frozen=True, slots=True)
class SetModel:
    """Install a pointing model (its JSON form, or None for none) at the next cycle boundary."""

    model_json: str | None
    model_id: int | None = None
    name: str | None = None


@dataclass(frozen=True, slots=True)
class MeasureStar:
    camera: bool
    target_name: str | None = None


@dataclass(frozen=True, slots=True)
class Shutdown:
    """Stop the cycle (a moving mount is stopped first) and end the controller process."""


# --- envelopes ------------------------------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class Request:
    id: int
    command: object


@dataclass(frozen=True, slots=True)
class ErrorInfo:
    """An error raised by a handler: the name of its class in service.errors and its message."""

    kind: str
    message: str


#: A cycle that started this much after its tick, or after missed ticks, travels in the snapshot
#: with its times (GET /api/v1/late-cycles): when it was due, so that it can be set beside what
#: else the machine did then.
LATE_CYCLE_S = 500e-6


@dataclass(frozen=True, slots=True)
class Snapshot:
    """The controller's state after a cycle: what ``GET /status`` shows, and the samples since the
    last snapshot for the ``/metrics`` histograms (seconds)."""

    seq: int
    status: dict
    info: dict
    encoder: object = None  # the latest EncoderReading, as read
    lateness_s: tuple = ()
    cycle_s: tuple = ()
    stages_s: dict = field(default_factory=dict)  # stage name -> that stage's times since the last one
    mono_s: float = 0.0  # CLOCK_MONOTONIC when it was taken (the same clock in both processes)
    #: (due, lateness, missed ticks) of the cycles since the last one that started more than
    #: LATE_CYCLE_S after their tick or after missed ticks; due is CLOCK_MONOTONIC
    late_cycles: tuple = ()


@dataclass(frozen=True, slots=True)
class Reply:
    id: int
    result: object = None
    error: ErrorInfo | None = None
    snapshot: Snapshot | None = None
    received_mono_s: float = 0.0  # when the controller read the request
    done_mono_s: float = 0.0  # when the command had taken effect


@dataclass(frozen=True, slots=True)
class Welcome:
    """The controller's answer to Hello: what it is and the state it is in."""

    pid: int
    snapshot: Snapshot
    protocol: int = PROTOCOL_VERSION
    extra: dict = field(default_factory=dict)
