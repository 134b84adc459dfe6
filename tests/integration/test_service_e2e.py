"""End to end: real HTTP (uvicorn, httpx) -> command cycle -> Modbus TCP driver -> simulated mount.

The pointing model used here is fitted (through the API) to a run made by the simulator's own
physics, so "within 1 arcsec" checks the whole chain: fit, model storage and activation, the
reverse model in the cycle, the profile, the driver and the device's servo, against where the
simulated telescope really points.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from service.control.targets import Sidereal
from service.pointing.geometry import sky_separation_arcsec
from service.pointing.observations import write_csv
from simulator import physics
from simulator.config import SimulatorConfig
from tests.helpers import simulated_run
from tests.service_harness import RunningService

pytestmark = pytest.mark.slow


def fitted_model_body(name: str = "basic from the simulator", activate: bool = True) -> dict:
    """A POST /models body: the basic model fitted to a noiseless run of the simulator's truth."""
    obs = simulated_run(SimulatorConfig().errors, n=60, noise_arcsec=0.0, seed=3)
    return {"name": name, "activate": activate, "fit": {"observations": write_csv(obs), "preset": "basic"}}


def true_pointing(svc: RunningService) -> tuple[float, float]:
    return svc.device_call(svc.simulator.device.true_pointing)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    # The simulated clock runs 10x faster, so the long slews take seconds (the physics is the same).
    with RunningService(tmp_path_factory.mktemp("svc"), speed=10.0) as service:
        yield service


def test_slew_settles_within_one_arcsec_with_the_model_applied(svc):
    # Without a model the paper-sized errors (~40") show.
    r = svc.post("/slew", {"l_deg": -25.0, "b_deg": 35.0})
    assert r.status_code == 200, r.text
    svc.wait_for(lambda s: s["state"] == "TRACKING", "the first slew to settle")
    l_true, b_true = true_pointing(svc)
    error_without = float(sky_separation_arcsec(l_true, b_true, -25.0, 35.0))
    assert error_without > 10.0

    r = svc.post("/models", fitted_model_body())
    assert r.status_code == 201, r.text
    created = r.json()
    assert created["active"] is True and created["source"] == "fit"
    assert created["fit"]["stats"]["psd_arcsec"] < 0.5
    assert svc.status()["model"] == {"id": created["id"], "name": created["name"]}

    target = (20.0, -30.0)
    r = svc.post("/slew", {"l_deg": target[0], "b_deg": target[1]})
    assert r.status_code == 200, r.text
    s = svc.wait_for(lambda s: s["state"] == "TRACKING" and s["target"]["l_deg"] == target[0], "the slew to settle")
    assert s["on_target"] is True
    l_true, b_true = true_pointing(svc)
    error_with = float(sky_separation_arcsec(l_true, b_true, *target))
    print(f"\nslew: pointing error without the model {error_without:.2f}\", with it {error_with:.3f}\"")
    assert error_with < 1.0
    # The command differs from the target by the model (tens of arcsec).
    cmd_offset = math.hypot(s["target"]["command_l_deg"] - target[0], s["target"]["command_b_deg"] - target[1]) * 3600
    assert cmd_offset > 10.0

    # Horizon coordinates too.
    r = svc.post("/slew", {"az_deg": 120.0, "el_deg": 50.0})
    assert r.status_code == 200, r.text
    s = svc.wait_for(lambda s: s["state"] == "TRACKING" and s["target"]["kind"] == "fixed" and s["target"]["given"] == "azel", "the az/el slew")
    l_true, b_true = true_pointing(svc)
    az, el = physics.lb_to_azel(l_true, b_true)
    sep = float(sky_separation_arcsec(*physics.azel_to_lb(120.0, 50.0), l_true, b_true))
    assert sep < 1.0, (az, el)


def test_bad_requests_are_refused_with_plain_messages_and_change_nothing(svc):
    before = svc.status()
    models_before = svc.get("/models").json()
    cases = [
        ("/slew", {"l_deg": 10.0}, 422, "give both l_deg and b_deg"),
        ("/slew", {"l_deg": 10.0, "b_deg": 5.0, "az_deg": 3.0, "el_deg": 40.0}, 422, "not both"),
        ("/slew", {"l_deg": "north", "b_deg": 5.0}, 422, "l_deg"),
        ("/slew", {"l_deg": 0.0, "b_deg": 88.0}, 422, "keyhole"),
        ("/slew", {"az_deg": 90.0, "el_deg": 1.0}, 422, "horizon"),
        ("/slew", {"l_deg": 1.0, "b_deg": 1.0, "speed": 3}, 422, "unknown field"),
        ("/track", {"ra_deg": 400.0, "dec_deg": 0.0}, 422, "ra_deg"),
        ("/models", {"name": "x", "terms": [{"code": "NOPE", "value_arcsec": 1.0}]}, 422, "NOPE"),
        ("/models", {"name": "x"}, 422, "give one of terms"),
        ("/models/9999/activate", None, 404, "no model with id 9999"),
        ("/fit", {"observations": "l_deg,b_deg\n1,2\n", "preset": "basic"}, 422, "dl_arcsec"),
    ]
    for path, body, code, words in cases:
        r = svc.post(path, body)
        assert r.status_code == code, (path, body, r.text)
        payload = r.json()
        assert set(payload) == {"error", "message"} and words in payload["message"], (path, payload)
        assert "Traceback" not in r.text
    r = svc.post("/slew", content=b"{not json", headers={"content-type": "application/json"})
    assert r.status_code == 422 and "JSON" in r.json()["message"]
    r = svc.get("/models/12345")
    assert r.status_code == 404 and r.json()["error"] == "not_found_error"
    r = svc.get("/no/such/thing")
    assert r.status_code == 404 and "/docs" in r.json()["message"]
    after = svc.status()
    assert _static(after["target"]) == _static(before["target"]) and svc.get("/models").json() == models_before


#: The target's read-back on the sky moves with the Earth even when the target does not.
READBACK_KEYS = {"ra_j2000_deg", "dec_j2000_deg", "ra_apparent_deg", "dec_apparent_deg", "ha_deg"}


def _static(target: dict | None) -> dict | None:
    return None if target is None else {k: v for k, v in target.items() if k not in READBACK_KEYS}


def test_token_is_required_for_every_change(svc):
    models_before = svc.get("/models").json()
    state_before = _static(svc.status()["target"])
    for headers in ({}, {"Authorization": "Bearer wrong-token-0000000000"}, {"Authorization": "Basic abc"}):
        for path, body in (("/slew", {"l_deg": 5.0, "b_deg": 5.0}), ("/stop", None),
                           ("/models", {"name": "sneaky", "terms": [{"code": "IL", "value_arcsec": 5.0}]}),
                           ("/models/1/activate", None), ("/reset", None)):
            r = svc.post(path, body, auth=False, headers=headers)
            assert r.status_code == 401, (path, headers, r.text)
            assert r.headers["www-authenticate"] == "Bearer"
    assert svc.get("/models").json() == models_before
    assert _static(svc.status()["target"]) == state_before
    assert svc.get("/audit").status_code == 401
    audit = svc.get("/audit", params={"limit": 5}, headers=svc.auth).json()
    assert audit[0]["status"] == 401 and audit[0]["outcome"] == "refused" and audit[0]["count"] >= 15
    assert audit[0]["action"] == "refused calls" and "127.0.0.1" in audit[0]["who"]
    assert audit[0]["detail"]["actions"]["POST /api/v1/reset"] == 3


def test_fit_suggest_and_observations_over_http_match_the_numerics(svc):
    from service.pointing.fit import fit
    from service.pointing.terms import resolve_codes

    obs = simulated_run(SimulatorConfig().errors, n=40, noise_arcsec=1.0, seed=11)
    text = write_csv(obs)
    r = svc.post("/fit", content=text.encode(), params={"preset": "basic"}, headers={"content-type": "text/csv"})
    assert r.status_code == 200, r.text
    expected = fit(obs, resolve_codes("xy", "basic", None))
    got = r.json()
    assert [t["code"] for t in got["terms"]] == list(expected.codes)
    assert np.allclose([t["value_arcsec"] for t in got["terms"]], expected.values_, atol=1e-9)
    assert got["stats"]["psd_arcsec"] == pytest.approx(expected.stats.psd, abs=1e-9)

    r = svc.post("/observations", {"name": "run 11", "observations": text})
    assert r.status_code == 201, r.text
    set_id = r.json()["id"]
    assert r.json()["n"] == 40
    listed = svc.get("/observations").json()
    assert any(s["id"] == set_id and s["n"] == 40 for s in listed)
    r = svc.post("/suggest", {"observation_set_id": set_id, "preset": "basic"})
    assert r.status_code == 200, r.text
    assert r.json()["base"]["stats"]["psd_arcsec"] == pytest.approx(expected.stats.psd, abs=1e-9)
    assert "candidates" in r.json()
    r = svc.post("/diagnose", {"observation_set_id": set_id, "preset": "basic"})
    assert r.status_code == 200, r.text
    assert "diagnosis" in r.json() and r.json()["plots"]
    png = svc.http.get(r.json()["plots"][0].split("/api/v1", 1)[1])
    assert png.status_code == 200 and png.content.startswith(b"\x89PNG")
    assert svc.get("/plots/0123456789abcdef/../../x.png").status_code == 404
    csv_back = svc.get(f"/observations/{set_id}", params={"format": "csv"})
    assert csv_back.status_code == 200 and csv_back.text.startswith("# mount: xy")


def test_track_a_star_for_simulated_minutes(tmp_path):
    speed = 10.0
    with RunningService(tmp_path / "track", speed=speed) as svc:
        r = svc.post("/models", fitted_model_body())
        assert r.status_code == 201, r.text
        controller = svc.controller
        epoch = controller.time_source.epoch_unix_s
        site = svc.config.site
        # A star about 60 deg up in the south-east now, so it rises through the run.
        utc_now = epoch + svc.device_call(svc.simulator.device.clock.now_s)
        star = None
        for ra in np.arange(0.0, 360.0, 2.0):
            candidate = Sidereal(float(ra), 20.0, site)
            place = candidate.observed(utc_now)
            if 55.0 < place.el_deg < 65.0 and 100.0 < place.az_deg < 180.0:
                star = candidate
                break
        assert star is not None
        r = svc.post("/track", {"ra_deg": star.ra_deg, "dec_deg": star.dec_deg, "name": "test star"})
        assert r.status_code == 200, r.text
        svc.wait_for(lambda s: s["state"] == "TRACKING", "the star to be acquired")
        device = svc.simulator.device

        def sample():  # in one step of the device, so the time and the place agree
            _, t, place = svc.simulator.atomic(("call", "update", ()), ("get", "time_s"), ("call", "true_pointing", ()))
            return t, place

        errors, walls, start_t, start_lb = [], [], None, None
        t_device = 0.0
        # Bounded by wall time, not by a count of polls: how many polls fit in 120 simulated
        # seconds depends on how fast this machine answers them.
        give_up = time.monotonic() + 120.0 / speed * 4 + 60.0
        while time.monotonic() < give_up:
            wall_before = time.monotonic()
            t_device, (l_true, b_true) = svc.device_call(sample)
            walls.append((wall_before, time.monotonic()))
            if start_t is None:
                start_t, start_lb = t_device, (l_true, b_true)
            star_l, star_b = star.true_lb(epoch + t_device)
            errors.append(float(sky_separation_arcsec(l_true, b_true, star_l, star_b)))
            if t_device - start_t >= 120.0:
                break
            assert svc.status()["state"] == "TRACKING"
            svc.controller  # keep polling through the API's state, not a sleep
        late_cycles = svc.get("/late-cycles").json()["cycles"]
        errors, walls = np.array(errors), np.array(walls)
        # A cycle the machine held back (a stall of the whole machine, or another process on the
        # controller's CPU) leaves the axes where the last command put them until the next one:
        # at 10x a 100 ms stall is a second of sky, 15", and the servo takes about 40 ms of wall
        # time (0.4 simulated s) to catch up. Samples from the last punctual tick before such a
        # cycle to 0.1 s after it are the machine's doing, not the pointing's, and are set aside
        # (the controller lists those cycles with when they were due); the rest must hold the star.
        period = 1.0 / svc.config.cycle.rate_hz
        held = np.zeros(errors.size, dtype=bool)
        for late in late_cycles:
            lateness = late["lateness_us"] * 1e-6
            if late["missed_ticks"] == 0 and lateness < 2e-3:
                continue  # at most 0.3" at 10x
            first = late["due_monotonic_s"] - (late["missed_ticks"] + 1) * period
            last = late["due_monotonic_s"] + lateness + 0.1
            held |= (walls[:, 1] > first) & (walls[:, 0] < last)
        punctual = errors[~held]
        moved = float(sky_separation_arcsec(*start_lb, l_true, b_true)) / 3600.0
        print(f"\ntrack: {t_device - start_t:.0f} simulated s, {errors.size} samples, star moved {moved:.2f} deg; "
              f"error median {np.median(errors):.2f}\", p99 {np.percentile(errors, 99):.2f}\", max {errors.max():.2f}\"; "
              f"{held.sum()} samples near cycles the machine held back; without them p99 "
              f"{np.percentile(punctual, 99):.2f}\", max {punctual.max():.2f}\"")
        assert t_device - start_t >= 120.0 and moved > 0.3
        # At 10x each 10 ms cycle is 0.1 s of sky motion (up to 1.5"): the samples fall between cycles.
        assert held.mean() < 0.1, f"the machine held back the controller for {held.mean():.0%} of the samples"
        assert np.median(errors) < 1.0
        assert np.percentile(punctual, 99) < 2.0
        assert errors.max() < 60.0  # never lost, even in a stall (100 ms of a busy machine costs 15" at 10x)


def test_pulling_the_link_faults_within_three_cycles_and_the_axes_stop(tmp_path):
    with RunningService(tmp_path / "fault") as svc:
        r = svc.post("/slew", {"l_deg": 40.0, "b_deg": 20.0})
        assert r.status_code == 200
        svc.wait_for(lambda s: s["state"] == "SLEWING" and s["target"] and "setpoint_l_deg" in s["target"], "the slew")
        device = svc.simulator.device
        svc.device_call(setattr, device.faults, "drop_link", True)
        s = svc.wait_for(lambda s: s["state"] == "FAULT", "FAULT after the link was pulled")
        assert "link" in s["fault"]
        transition = svc.controller.sm.history[-1]
        assert 1 <= transition.cycle - svc.controller.link.last_good_cycle <= 3, (transition, s["link"])
        assert s["link"]["ok"] is False

        # The device's watchdog brakes the axes when the controller goes silent.
        for _ in range(1000):
            moving = svc.device_call(lambda: device.update() or device.axis_l.moving or device.axis_b.moving)
            if not moving:
                break
            svc.status()
        assert not moving
        # Still FAULT after the link is back: leaving needs an explicit reset.
        svc.device_call(setattr, device.faults, "drop_link", False)
        svc.device_call(lambda: None)
        r = svc.post("/slew", {"l_deg": 1.0, "b_deg": 1.0})
        assert r.status_code == 409 and "FAULT" in r.json()["message"]
        for _ in range(200):
            r = svc.post("/reset")
            if r.status_code == 200:
                break
        assert r.status_code == 200, r.text
        assert svc.status()["state"] == "IDLE"

        # A drive fault with the link up: FAULT, and reset refused until its cause is gone.
        svc.device_call(setattr, device.faults, "drive_fault", True)
        s = svc.wait_for(lambda s: s["state"] == "FAULT", "FAULT on a drive fault")
        assert "DRIVE_FAULT" in s["fault"]
        r = svc.post("/reset")
        assert r.status_code == 409 and "refused" in r.json()["message"]
        svc.device_call(setattr, device.faults, "drive_fault", False)
        r = svc.post("/reset")
        assert r.status_code == 200, r.text
        assert svc.status()["state"] == "IDLE"

        # A stuck encoder (stale data the drive notices) during a slew: FAULT, axes braked.
        assert svc.post("/slew", {"l_deg": 30.0, "b_deg": 25.0}).status_code == 200
        svc.wait_for(lambda s: s["state"] == "SLEWING" and s["encoder"]["l_deg"] > 2.0, "the slew to be under way")
        svc.device_call(setattr, device.faults, "stuck_encoder", "L")
        s = svc.wait_for(lambda s: s["state"] == "FAULT", "FAULT on a stuck encoder")
        assert "stale" in s["fault"] or "ENCODER" in s["fault"], s["fault"]
        assert not svc.device_call(lambda: device.update() or device.axis_l.mode.value != "hold")


def test_the_active_model_survives_a_restart(tmp_path):
    data = tmp_path / "restart"
    with RunningService(data) as svc:
        r = svc.post("/models", {"name": "by hand", "terms": [{"code": "IL", "value_arcsec": 12.5},
                                                             {"code": "IB", "value_arcsec": -3.0}]})
        assert r.status_code == 201
        first = r.json()["id"]
        r = svc.post("/models", fitted_model_body(activate=False))
        second = r.json()["id"]
        r = svc.post(f"/models/{second}/activate")
        assert r.status_code == 200 and r.json()["cycle"] >= 0
        r = svc.post(f"/models/{first}/activate")
        assert r.status_code == 200
    with RunningService(data) as svc:
        r = svc.get("/models/active")
        assert r.status_code == 200 and r.json()["id"] == first and r.json()["name"] == "by hand"
        assert svc.status()["model"] == {"id": first, "name": "by hand"}
        assert [m["id"] for m in svc.get("/models").json()] == [first, second]
        # The model is really in force: the command differs from the target by IL, IB.
        svc.post("/slew", {"l_deg": 5.0, "b_deg": 5.0})
        s = svc.wait_for(lambda s: s["state"] == "TRACKING", "the slew")
        assert s["target"]["command_l_deg"] == pytest.approx(5.0 - 12.5 / 3600.0, abs=1e-9)
        assert s["target"]["command_b_deg"] == pytest.approx(5.0 + 3.0 / 3600.0, abs=1e-9)
