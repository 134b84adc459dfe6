"""Metrics kept by the command cycle: lateness, overruns, missed ticks, link errors, stage times.

Recording is allocation-free (preallocated ring buffers of the last :data:`WINDOW` cycles);
percentiles are computed only when asked (by ``GET /status`` or the benchmark).
"""

from __future__ import annotations

import numpy as np

WINDOW = 8192
STAGES = ("read", "target", "model", "limits", "write", "total")


class Ring:
    __slots__ = ("data", "n", "i", "count")

    def __init__(self, size: int = WINDOW) -> None:
        self.data = np.zeros(size)
        self.n = 0
        self.i = 0
        self.count = 0  # values ever added (the controller sends the new ones to the API)

    def add(self, value: float) -> None:
        self.count += 1
        self.data[self.i] = value
        self.i = (self.i + 1) % self.data.shape[0]
        if self.n < self.data.shape[0]:
            self.n += 1

    def values(self) -> np.ndarray:
        return self.data[: self.n] if self.n < self.data.shape[0] else self.data

    def summary_us(self) -> dict:
        v = self.values()
        if v.size == 0:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        p50, p99 = np.percentile(v, [50, 99])
        return {"p50_us": float(p50) * 1e6, "p99_us": float(p99) * 1e6, "max_us": float(v.max()) * 1e6}

    def summary(self, unit: str = "arcsec") -> dict:
        v = self.values()
        if v.size == 0:
            return {"n": 0, f"p50_{unit}": None, f"p99_{unit}": None, f"max_{unit}": None}
        p50, p99 = np.percentile(v, [50, 99])
        return {"n": int(v.size), f"p50_{unit}": float(p50), f"p99_{unit}": float(p99), f"max_{unit}": float(v.max())}

    def clear(self) -> None:
        self.n = self.i = 0


class CycleMetrics:
    def __init__(self) -> None:
        self.cycles = 0
        self.missed_ticks = 0
        self.overruns = 0  # cycles whose work took longer than one period
        self.link_errors = 0
        self.stale_readings = 0
        self.extrapolated_readings = 0  # cycles run on a reading extrapolated from the last good one
        self.measurements_deferred = 0  # star measurements put off to the next cycle (a late cycle)
        self.model_swaps = 0
        self.lateness = Ring()
        self.stages = {name: Ring() for name in STAGES}
        self.following = Ring()  # following error (arcsec: encoders - setpoint trajectory) while TRACKING
        self.target_error = Ring()  # encoders - the target's own place (arcsec) while TRACKING

    def reset_window(self) -> None:
        """Forget the timing windows (the benchmark measures one configuration at a time)."""
        self.lateness.clear()
        for ring in self.stages.values():
            ring.clear()
        self.missed_ticks = self.overruns = 0

    def summary(self, rate_hz: float) -> dict:
        lat = self.lateness.summary_us()
        return {
            "rate_hz": rate_hz,
            "cycles": self.cycles,
            "lateness_p50_us": lat["p50_us"],
            "lateness_p99_us": lat["p99_us"],
            "lateness_max_us": lat["max_us"],
            "overruns": self.overruns,
            "missed_ticks": self.missed_ticks,
            "link_errors": self.link_errors,
            "stale_readings": self.stale_readings,
            "extrapolated_readings": self.extrapolated_readings,
            "measurements_deferred": self.measurements_deferred,
            "model_swaps": self.model_swaps,
            "stages": {name: ring.summary_us() for name, ring in self.stages.items()},
            "following_error": self.following.summary("arcsec"),
            "target_error": self.target_error.summary("arcsec"),
        }
