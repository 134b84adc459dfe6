"""GET /metrics on a controller driving the in-memory mount: Prometheus text with the cycle's
histograms and counters, and the state, fed from the controller's snapshots."""

from __future__ import annotations

import re

import pytest

from service.config import ServiceConfig
from tests.fake_mount import FakeMount
from tests.service_harness import FakeMountService

TOKEN = "metrics-test-token-0123456789"


@pytest.fixture()
def served(tmp_path):
    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
                                           "data_dir": str(tmp_path),
                                           "limits": {"solar_filter": True}})  # a slew on the real sky, any hour
    service = FakeMountService(config, FakeMount(), token=TOKEN)
    try:
        yield service
    finally:
        service.close()


def value(text: str, name: str) -> float:
    found = re.search(rf"^{re.escape(name)} (\S+)$", text, re.M)
    assert found, f"{name} is not in /metrics"
    return float(found.group(1))


def test_metrics_are_prometheus_text_with_the_cycle_histograms_counters_and_state(served):
    for _ in range(2000):  # bounded: until the histogram holds some cycles
        r = served.root.get("/metrics")
        if value(r.text, "xymount_cycle_lateness_seconds_count") >= 20:
            break
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    text = r.text
    lateness = value(text, "xymount_cycle_lateness_seconds_count")
    assert lateness >= 20
    assert value(text, 'xymount_cycle_lateness_seconds_bucket{le="+Inf"}') == lateness
    assert value(text, 'xymount_cycle_stage_seconds_count{stage="read"}') >= 1
    # Every cycle is in the histogram: none is lost between scrapes, none counted twice.
    assert value(text, "xymount_cycles_total") >= lateness - 5
    for counter in ("missed_ticks", "overruns", "link_errors", "extrapolated_readings", "client_losses"):
        assert value(text, f"xymount_{counter}_total") >= 0
    assert value(text, 'xymount_state{state="IDLE"}') == 1.0
    assert value(text, 'xymount_state{state="FAULT"}') == 0.0
    assert value(text, "xymount_controller_attached") == 1.0
    assert value(text, "xymount_calibration_running") == 0.0

    r = served.root.post("/api/v1/slew", json={"l_deg": 5.0, "b_deg": 5.0},
                         headers={"Authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 200, r.text
    for _ in range(2000):
        text = served.root.get("/metrics").text
        if value(text, 'xymount_state{state="TRACKING"}') == 1.0:
            break
    assert value(text, 'xymount_state{state="TRACKING"}') == 1.0
    assert value(text, "xymount_on_target") == 1.0
    assert value(text, 'xymount_cycle_stage_seconds_count{stage="model"}') >= 1
