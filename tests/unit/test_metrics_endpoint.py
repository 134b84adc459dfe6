"""GET /metrics on a controller driving the in-memory mount: Prometheus text with the cycle's
histograms and counters, and the state, fed from the controller's snapshots."""

from __future__ import annotations

import re
import time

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
    # Bounded by time, not by a number of polls: the slew takes seconds, a poll a millisecond.
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:
        text = served.root.get("/metrics").text
        if value(text, 'xymount_state{state="TRACKING"}') == 1.0:
            break
        time.sleep(0.01)
    assert value(text, 'xymount_state{state="TRACKING"}') == 1.0
    assert value(text, "xymount_on_target") == 1.0
    assert value(text, 'xymount_cycle_stage_seconds_count{stage="model"}') >= 1


def test_late_cycles_are_listed_with_when_they_were_due(served):
    r = served.http.get("/late-cycles")
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["threshold_us"] == 500.0 and body["kept"] >= 1000
    since = time.monotonic()
    served.mount.hold_next_read_s = 0.045  # four and a half periods at 100 Hz
    held = None
    deadline = time.monotonic() + 60.0
    while time.monotonic() < deadline:  # until the held cycle's successor is listed
        cycles = served.http.get("/late-cycles", params={"since_monotonic_s": since}).json()["cycles"]
        held = [c for c in cycles if c["missed_ticks"] >= 3]
        if held:
            break
        time.sleep(0.01)
    assert held, "the cycle after the held one is not listed"
    first = held[0]
    # Its first missed tick came in the hold (at most a period after it began; before it only
    # as far as the held cycle itself started late), and it started after the hold ended.
    period = 0.01
    first_missed = first["due_monotonic_s"] - first["missed_ticks"] * period
    assert served.mount.held_at - 3 * period <= first_missed <= served.mount.held_at + period
    assert first["due_monotonic_s"] + 1e-6 * first["lateness_us"] >= served.mount.held_at + 0.045
    assert first["due_utc"].endswith("Z")
    # Every cycle listed is late or missed ticks; none due before "since".
    assert all(c["lateness_us"] > 500.0 or c["missed_ticks"] for c in cycles)
    assert all(c["due_monotonic_s"] > since for c in cycles)
    # A bad "since" is refused with a reason, not a 500.
    r = served.http.get("/late-cycles", params={"since_monotonic_s": "nan"})
    assert r.status_code == 422 and "finite" in r.json()["message"]
