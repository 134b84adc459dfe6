"""The simulated mount's configuration: a JSON file, validated with messages that name the key.

Every section is optional; what is left out takes the default shown in
``simulator/data/example_config.json`` and ``docs/protocol.md``.  The true geometry starts
from the paper-sized errors (:data:`simulator.physics.PAPER_SIZE_ERRORS`, about 40" total);
``"errors"`` overrides single terms and ``"errors_preset": "none"`` starts from a perfect mount.
Unknown keys are an error, not ignored: a typo must not silently give a different mount.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

from service.errors import ConfigError
from simulator.faults import FAULT_NAMES
from simulator.physics import PAPER_SIZE_ERRORS, MountErrors

DEFAULT_COUNTS_PER_REV = 1 << 26


@dataclass(frozen=True)
class AxisConfig:
    """One axis: travel, servo limits and encoder."""

    min_deg: float
    max_deg: float
    max_rate_deg_s: float = 4.0
    max_accel_deg_s2: float = 2.0
    counts_per_rev: int = DEFAULT_COUNTS_PER_REV
    position_window_arcsec: float = 1.0


@dataclass(frozen=True)
class CameraConfig:
    fov_radius_arcsec: float = 1800.0  # a 1 degree wide field
    noise_arcsec: float = 0.3  # 1-sigma centroid noise per axis
    available: bool = True


@dataclass(frozen=True)
class SimulatorConfig:
    errors: MountErrors = PAPER_SIZE_ERRORS
    axis_l: AxisConfig = AxisConfig(min_deg=-100.0, max_deg=100.0)
    axis_b: AxisConfig = AxisConfig(min_deg=-85.0, max_deg=85.0)
    camera: CameraConfig = CameraConfig()
    watchdog_timeout_s: float = 1.0
    seed: int = 1
    start_l_deg: float = 0.0
    start_b_deg: float = 0.0
    vendor: str = "xymount"
    model: str = "SIM-XY"
    firmware: str = "1.0"
    faults: dict = field(default_factory=dict)
    #: Offer the one-transaction cycle (Modbus function 23, the CYC line); false acts as a drive
    #: that only knows separate reads and writes.
    cycle_transaction: bool = True


_TOP_KEYS = {"errors", "errors_preset", "axes", "camera", "watchdog_timeout_s", "seed", "start",
             "device", "faults", "comment"}
_AXIS_KEYS = {"min_deg", "max_deg", "max_rate_deg_s", "max_accel_deg_s2", "counts_per_rev",
              "position_window_arcsec"}


def load_config(path: str | Path) -> SimulatorConfig:
    """Read and validate a simulator configuration file."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(f"cannot read simulator configuration {path}: {exc.strerror or exc}") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from exc
    try:
        return config_from_dict(data)
    except ConfigError as exc:
        raise ConfigError(f"{path}: {exc}") from exc


def config_from_dict(data: dict) -> SimulatorConfig:
    """Validate a configuration mapping (the parsed JSON file)."""
    _mapping(data, "the configuration")
    _known(data, _TOP_KEYS, "the configuration")
    if not isinstance(data.get("comment", ""), str):
        raise ConfigError("comment must be a string")
    preset = data.get("errors_preset", "paper")
    if preset not in ("paper", "none"):
        raise ConfigError(f"errors_preset must be \"paper\" or \"none\", got {preset!r}")
    base = PAPER_SIZE_ERRORS if preset == "paper" else MountErrors()
    errors = base
    if "errors" in data:
        _mapping(data["errors"], "errors")
        merged = base.to_dict()
        merged.update(data["errors"])
        try:
            errors = MountErrors.from_dict(merged)
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"errors: {exc}") from exc

    axes = data.get("axes", {})
    _mapping(axes, "axes")
    _known(axes, {"L", "B"}, "axes")
    axis_l = _axis(axes.get("L", {}), SimulatorConfig.axis_l, "axes.L")
    axis_b = _axis(axes.get("B", {}), SimulatorConfig.axis_b, "axes.B")
    if axis_l.min_deg < -180 or axis_l.max_deg > 180:
        raise ConfigError("axes.L: travel must lie within [-180, 180] degrees")
    if axis_b.min_deg < -90 or axis_b.max_deg > 90:
        raise ConfigError("axes.B: travel must lie within [-90, 90] degrees")

    camera_data = data.get("camera", {})
    _mapping(camera_data, "camera")
    _known(camera_data, {"fov_radius_arcsec", "noise_arcsec", "available"}, "camera")
    camera = CameraConfig(
        fov_radius_arcsec=_number(camera_data, "fov_radius_arcsec", CameraConfig.fov_radius_arcsec, "camera", minimum=1.0),
        noise_arcsec=_number(camera_data, "noise_arcsec", CameraConfig.noise_arcsec, "camera", minimum=0.0),
        available=_bool(camera_data, "available", True, "camera"),
    )

    start = data.get("start", {})
    _mapping(start, "start")
    _known(start, {"l_deg", "b_deg"}, "start")
    start_l = _number(start, "l_deg", 0.0, "start")
    start_b = _number(start, "b_deg", 0.0, "start")
    if not (axis_l.min_deg <= start_l <= axis_l.max_deg and axis_b.min_deg <= start_b <= axis_b.max_deg):
        raise ConfigError(f"start: ({start_l}, {start_b}) degrees is outside the axis travel")

    device = data.get("device", {})
    _mapping(device, "device")
    _known(device, {"vendor", "model", "firmware", "cycle_transaction"}, "device")
    texts = {}
    for key, default in (("vendor", "xymount"), ("model", "SIM-XY"), ("firmware", "1.0")):
        value = device.get(key, default)
        if not isinstance(value, str) or not value or " " in value or len(value) > 8 or not value.isascii():
            raise ConfigError(f"device.{key} must be one ASCII word of 1-8 characters, got {value!r}")
        texts[key] = value
    major, dot, minor = texts["firmware"].partition(".")
    if not (major.isdigit() and dot and minor.isdigit() and int(major) < 256 and int(minor) < 256):
        raise ConfigError(f"device.firmware must look like \"1.0\" (major.minor, each < 256), got {texts['firmware']!r}")

    faults = data.get("faults", {})
    _mapping(faults, "faults")
    _known(faults, set(FAULT_NAMES), "faults")

    seed = data.get("seed", 1)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ConfigError(f"seed must be a non-negative whole number, got {seed!r}")
    return SimulatorConfig(
        errors=errors, axis_l=axis_l, axis_b=axis_b, camera=camera,
        watchdog_timeout_s=_number(data, "watchdog_timeout_s", 1.0, "the configuration", minimum=0.0, maximum=65.535),
        seed=seed, start_l_deg=start_l, start_b_deg=start_b, faults=dict(faults),
        cycle_transaction=_bool(device, "cycle_transaction", True, "device"), **texts)


def _axis(data, default: AxisConfig, where: str) -> AxisConfig:
    _mapping(data, where)
    _known(data, _AXIS_KEYS, where)
    cpr = data.get("counts_per_rev", default.counts_per_rev)
    if isinstance(cpr, bool) or not isinstance(cpr, int) or not 360 <= cpr <= 1 << 31 or cpr % 4:
        raise ConfigError(f"{where}.counts_per_rev must be a whole multiple of 4 in [360, 2**31], got {cpr!r}")
    axis = AxisConfig(
        min_deg=_number(data, "min_deg", default.min_deg, where),
        max_deg=_number(data, "max_deg", default.max_deg, where),
        max_rate_deg_s=_number(data, "max_rate_deg_s", default.max_rate_deg_s, where, minimum=1e-6),
        max_accel_deg_s2=_number(data, "max_accel_deg_s2", default.max_accel_deg_s2, where, minimum=1e-6),
        counts_per_rev=cpr,
        position_window_arcsec=_number(data, "position_window_arcsec", default.position_window_arcsec, where, minimum=0.0),
    )
    if axis.min_deg >= axis.max_deg:
        raise ConfigError(f"{where}: min_deg ({axis.min_deg}) must be below max_deg ({axis.max_deg})")
    return axis


def _mapping(value, where: str) -> None:
    if not isinstance(value, dict):
        raise ConfigError(f"{where} must be a JSON object, got {type(value).__name__}")


def _known(data: dict, known: set, where: str) -> None:
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"unknown key(s) {unknown} in {where}; known: {sorted(known)}")


def _number(data: dict, key: str, default: float, where: str, *, minimum: float | None = None,
            maximum: float | None = None) -> float:
    value = data.get(key, default)
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{where}: {key} must be a finite number, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{where}: {key} must be at least {minimum}, got {value!r}")
    if maximum is not None and value > maximum:
        raise ConfigError(f"{where}: {key} must be at most {maximum}, got {value!r}")
    return float(value)


def _bool(data: dict, key: str, default: bool, where: str) -> bool:
    value = data.get(key, default)
    if not isinstance(value, bool):
        raise ConfigError(f"{where}: {key} must be true or false, got {value!r}")
    return value
