"""``GET /metrics``: the controller's health in the Prometheus text format (prometheus-client).

Histograms are fed with every cycle's samples, which the controller sends with its snapshots
(so no cycle is left out, however rarely the scraper comes): ``xymount_cycle_lateness_seconds``
(tick lateness), ``xymount_cycle_stage_seconds{stage=...}`` (read, target, model, limits,
write, total).  The counters and gauges come from the latest snapshot at scrape time: cycles,
missed ticks, overruns, link errors, stale readings, extrapolated readings, client losses, the
state (one ``xymount_state{state=...}`` series per state, 1 for the current one), the following
error, whether the controller is attached, and the calibration run in progress.

``GET /api/v1/late-cycles`` (JSON) lists the last :data:`LATE_CYCLES_KEPT` cycles that started
more than 500 us after their tick or after missed ticks, each with when it was due (the
machine's CLOCK_MONOTONIC and UTC): a histogram says how many, this says when, so that a late
cycle can be set beside what else the machine did then.  The metrics live
in a registry of this app (not prometheus-client's global one), so two apps in one process
(tests) do not share numbers.  docs/service.md lists them.
"""

from __future__ import annotations

import collections
import datetime
import time
from typing import Annotated

from fastapi import APIRouter, Query, Request, Response
from prometheus_client import CollectorRegistry, Histogram, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.exposition import CONTENT_TYPE_LATEST

from service.api.gate import API_PREFIX
from service.control.messages import LATE_CYCLE_S
from service.control.states import State

#: How many late cycles GET /api/v1/late-cycles keeps (the oldest go first).
LATE_CYCLES_KEPT = 2048

_LATENESS_BUCKETS = (25e-6, 50e-6, 75e-6, 100e-6, 150e-6, 200e-6, 300e-6, 400e-6, 500e-6, 750e-6, 1e-3, 2e-3,
                     5e-3, 10e-3, 20e-3, 50e-3, 0.1)
_STAGE_BUCKETS = (10e-6, 25e-6, 50e-6, 100e-6, 200e-6, 500e-6, 1e-3, 2e-3, 5e-3, 10e-3, 20e-3, 50e-3)
_COUNTERS = (("cycles", "cycles run"), ("missed_ticks", "timer periods in which no cycle ran"),
             ("overruns", "cycles whose work took longer than one period"),
             ("link_errors", "failed transactions on the drive link"),
             ("stale_readings", "readings whose device clock did not advance"),
             ("extrapolated_readings", "cycles that used a reading extrapolated from the last good one"),
             ("model_swaps", "pointing models installed"))


class ServiceMetrics:
    """The app's metrics: histograms fed by snapshots, the rest read from the latest one."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry(auto_describe=True)
        self.lateness = Histogram("xymount_cycle_lateness_seconds", "how late each cycle started after its tick",
                                  buckets=_LATENESS_BUCKETS, registry=self.registry)
        self.stage = Histogram("xymount_cycle_stage_seconds", "time each stage of a cycle took",
                               ["stage"], buckets=_STAGE_BUCKETS, registry=self.registry)
        self.snapshot = None
        self.client = None
        #: (due CLOCK_MONOTONIC s, lateness s, missed ticks) of the latest late cycles, oldest first
        self.late_cycles: collections.deque = collections.deque(maxlen=LATE_CYCLES_KEPT)
        self.calibration = None
        self.registry.register(_Latest(self))

    def observe_snapshot(self, snap) -> None:
        self.snapshot = snap
        self.late_cycles.extend(snap.late_cycles)
        for value in snap.lateness_s:
            self.lateness.observe(value)
        total = self.stage.labels("total")
        for value in snap.cycle_s:
            total.observe(value)
        for name, values in snap.stages_s.items():
            child = self.stage.labels(name)
            for value in values:
                child.observe(value)

    def render(self) -> bytes:
        return generate_latest(self.registry)


class _Latest:
    """A collector that reads the latest snapshot when scraped."""

    def __init__(self, metrics: ServiceMetrics) -> None:
        self.metrics = metrics

    def describe(self):
        return []

    def collect(self):
        snap = self.metrics.snapshot
        client = self.metrics.client
        attached = GaugeMetricFamily("xymount_controller_attached", "1 while the API is attached to the controller")
        attached.add_metric([], 1.0 if client is not None and client.attached else 0.0)
        yield attached
        state_now = client.sm.state.value if client is not None else None
        state = GaugeMetricFamily("xymount_state", "the mount's state (1 for the current one)", labels=["state"])
        for s in State:
            state.add_metric([s.value], 1.0 if s.value == state_now else 0.0)
        yield state
        if snap is not None:
            cycle = snap.status.get("cycle") or {}
            for key, help_text in _COUNTERS:
                value = cycle.get(key)
                if value is not None:
                    family = CounterMetricFamily(f"xymount_{key}", help_text)
                    family.add_metric([], float(value))
                    yield family
            losses = CounterMetricFamily("xymount_client_losses", "times the controller stopped the axes because "
                                         "it lost the API process")
            losses.add_metric([], float(snap.info.get("client_losses") or 0))
            yield losses
            error = snap.status.get("following_error_arcsec")
            fe = GaugeMetricFamily("xymount_following_error_arcsec", "encoders minus the previous setpoint, on the sky "
                                   "(NaN without a target)")
            fe.add_metric([], float("nan") if error is None else float(error))
            yield fe
            on = GaugeMetricFamily("xymount_on_target", "1 when the mount is settled on its target")
            on.add_metric([], 1.0 if snap.status.get("on_target") else 0.0)
            yield on
            link = snap.status.get("link") or {}
            ok = GaugeMetricFamily("xymount_link_ok", "1 when the last transaction with the drive succeeded")
            ok.add_metric([], 1.0 if link.get("ok") else 0.0)
            yield ok
        manager = self.metrics.calibration
        if manager is not None:
            running = GaugeMetricFamily("xymount_calibration_running", "1 while a calibration run is in progress")
            star = GaugeMetricFamily("xymount_calibration_star_index", "index (0-based) of the star the run is on",
                                     labels=["run_id"])
            progress = manager.live_progress()
            running.add_metric([], 1.0 if progress else 0.0)
            for run_id, index in progress:
                star.add_metric([str(run_id)], float(-1 if index is None else index))
            yield running
            yield star


def build_metrics_router() -> APIRouter:
    router = APIRouter()

    @router.get("/metrics", tags=["monitoring"], response_class=Response,
                summary="Cycle lateness and stage histograms, counters, state, following error (Prometheus text)")
    async def metrics(request: Request) -> Response:
        service_metrics: ServiceMetrics = request.app.state.metrics
        service_metrics.client = request.app.state.controller
        return Response(service_metrics.render(), media_type=CONTENT_TYPE_LATEST)

    @router.get(f"{API_PREFIX}/late-cycles", tags=["monitoring"],
                summary="When the latest late cycles were due, how late they started, the ticks they missed")
    async def late_cycles(request: Request, since_monotonic_s: Annotated[float | None, Query(
            allow_inf_nan=False, description="only the cycles due after this CLOCK_MONOTONIC time")] = None) -> dict:
        service_metrics: ServiceMetrics = request.app.state.metrics
        to_unix = time.time() - time.monotonic()
        cycles = [{"due_monotonic_s": due,
                   "due_utc": datetime.datetime.fromtimestamp(due + to_unix, datetime.timezone.utc)
                   .isoformat(timespec="microseconds").replace("+00:00", "Z"),
                   "lateness_us": 1e6 * lateness, "missed_ticks": missed}
                  for due, lateness, missed in service_metrics.late_cycles
                  if since_monotonic_s is None or due > since_monotonic_s]
        return {"threshold_us": 1e6 * LATE_CYCLE_S, "kept": LATE_CYCLES_KEPT, "now_monotonic_s": time.monotonic(),
                "cycles": cycles}

    return router
