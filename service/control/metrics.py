"""Metrics kept by the command cycle: lateness, overruns, missed ticks, link errors, stage times.

Recording is allocation-free (preallocated ring buffers of the last :data:`WINDOW` cycles);
percentiles are computed only when asked.  Each ring's come from one sort of its values: the
controller process computes all of them every half second on the event loop that also runs the
cycle, and there a sort of a full window (about 0.1 ms; 0.7 ms for all nine rings) is what
``numpy.percentile`` is not (0.45 ms a ring, 4 ms for all nine on a quiet machine, more on a busy
one: under real-time scheduling a step that long between two cycles made some runs late,
bench/RESULTS.md).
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

    def stats(self) -> tuple[int, float, float, float] | None:
        """(count, p50, p99, max) of the values held, or None when there are none."""
        v = self.values()
        if v.size == 0:
            return None
        ordered = np.sort(v)
        return int(ordered.size), _percentile(ordered, 50.0), _percentile(ordered, 99.0), float(ordered[-1])

    def summary_us(self) -> dict:
        stats = self.stats()
        if stats is None:
            return {"p50_us": None, "p99_us": None, "max_us": None}
        _, p50, p99, top = stats
        return {"p50_us": p50 * 1e6, "p99_us": p99 * 1e6, "max_us": top * 1e6}

    def summary(self, unit: str = "arcsec") -> dict:
        stats = self.stats()
        if stats is None:
            return {"n": 0, f"p50_{unit}": None, f"p99_{unit}": None, f"max_{unit}": None}
        n, p50, p99, top = stats
        return {"n": n, f"p50_{unit}": p50, f"p99_{unit}": p99, f"max_{unit}": top}

    def clear(self) -> None:
        self.n = self.i = 0


def _percentile(ordered: np.ndarray, q: float) -> float:
    """The q-th percentile of sorted values, as ``numpy.percentile`` computes it by default
    (linear interpolation between the two nearest ranks)."""
    position = q / 100.0 * (ordered.size - 1)
    low = int(position)
    high = min(low + 1, ordered.size - 1)
    a, b = float(ordered[low]), float(ordered[high])
    t = position - low
    # numpy's own interpolation, rounding included: from the nearer end of the interval.
    return b - (b - a) * (1.0 - t) if t >= 0.5 else a + (b - a) * t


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
