"""The cycle's percentile summaries: numpy's numbers from one sort, and not computed every cycle."""

from __future__ import annotations

import numpy as np
import pytest

from service.control import server as server_module
from service.control.cycle import Controller
from service.control.metrics import CycleMetrics, Ring
from service.control.server import ControllerServer
from tests.fake_mount import FakeMount
from tests.unit.test_control_cycle import make_config


@pytest.mark.parametrize("n", [1, 2, 3, 7, 100, 8191])
def test_ring_percentiles_are_numpys(n):
    ring = Ring()
    values = np.random.default_rng(n).random(n) * 1e-3
    for value in values:
        ring.add(value)
    count, p50, p99, top = ring.stats()
    assert count == n
    assert (p50, p99) == tuple(np.percentile(values, [50, 99]))
    assert top == values.max()


def test_a_wrapped_ring_summarises_only_its_window():
    ring = Ring(size=16)
    values = np.random.default_rng(3).random(40)
    for value in values:
        ring.add(value)
    window = values[-16:]
    count, p50, p99, top = ring.stats()
    assert count == 16
    assert (p50, p99, top) == (*np.percentile(window, [50, 99]), window.max())
    assert Ring().stats() is None
    assert Ring().summary_us() == {"p50_us": None, "p99_us": None, "max_us": None}


def _filled() -> CycleMetrics:
    metrics = CycleMetrics()
    rng = np.random.default_rng(7)
    for _ in range(500):
        metrics.lateness.add(rng.random() * 1e-3)
        for ring in metrics.stages.values():
            ring.add(rng.random() * 1e-3)
        metrics.following.add(rng.random())
        metrics.target_error.add(rng.random())
    return metrics


def test_the_summary_is_numpys_for_every_ring():
    metrics = _filled()
    summary = metrics.summary(100.0)
    p50, p99 = np.percentile(metrics.lateness.values(), [50, 99])
    assert (summary["lateness_p50_us"], summary["lateness_p99_us"]) == (p50 * 1e6, p99 * 1e6)
    for name, ring in metrics.stages.items():
        assert summary["stages"][name]["p99_us"] == np.percentile(ring.values(), 99) * 1e6
    assert summary["following_error"]["p50_arcsec"] == np.percentile(metrics.following.values(), 50)
    assert summary["target_error"]["max_arcsec"] == metrics.target_error.values().max()


def test_the_controller_recomputes_the_percentiles_only_every_summary_interval(tmp_path, monkeypatch):
    """Snapshots go out every other cycle; the percentiles are computed every SUMMARY_INTERVAL_S."""
    controller = Controller(FakeMount(), make_config())
    server = ControllerServer(controller, tmp_path / "controller.sock")
    calls = []
    real = controller.metrics.summary
    monkeypatch.setattr(controller.metrics, "summary", lambda rate_hz: calls.append(rate_hz) or real(rate_hz))
    period = controller.period_s * server_module.SNAPSHOT_EVERY_CYCLES
    seconds = 2.0
    for k in range(int(round(seconds / period))):
        snapshot = server._snapshot(now=1000.0 + k * period)
        assert "lateness_p99_us" in snapshot.status["cycle"]
    assert len(calls) == round(seconds / server_module.SUMMARY_INTERVAL_S)
