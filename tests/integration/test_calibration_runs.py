"""Calibration runs through the API: planning errors, cancel and carry on, restart and resume,
the manual (operator or external camera) path, masks, diagnose plots, models from a run.

The whole service runs (uvicorn on an OS port, the Modbus driver, the simulated mount with its
clock running fast); runs are short (a few stars) to keep the tests quick.  Waits are bounded
polls of the API, never sleeps for a condition.
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from simulator import physics
from simulator.config import CameraConfig, SimulatorConfig
from tests.service_harness import FIXED_SKY_UTC_UNIX_S, RunningService

pytestmark = pytest.mark.slow

SPEED = 60.0


def noiseless() -> SimulatorConfig:
    return SimulatorConfig(camera=CameraConfig(noise_arcsec=0.0), seed=3)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    with RunningService(tmp_path_factory.mktemp("runs"), sim_config=noiseless(), speed=SPEED,
                        sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as service:
        yield service


def poll_run(svc, run_id: int, condition, what: str, max_polls: int = 20000) -> dict:
    for _ in range(max_polls):
        run = svc.get(f"/calibration/runs/{run_id}").json()
        if condition(run):
            return run
        time.sleep(0.01)
    raise AssertionError(f"gave up waiting for {what}: {run['state']} {run['progress']}")


def finished(run: dict) -> bool:
    return run["state"] != "running"


def settle_idle(svc) -> None:
    svc.wait_for(lambda s: s["state"] in ("IDLE", "TRACKING"), "the mount to come to rest", max_polls=20000)


# --- planning errors and refusals -----------------------------------------------------------------
@pytest.mark.parametrize("body,status,words", [
    ({"n_stars": 2}, 422, "n_stars"),
    ({"n_stars": 5, "mode": "robot"}, 422, "mode"),
    ({"n_stars": 5, "colour": "red"}, 422, "unknown field"),
    ({"n_stars": 5, "terms": "NOSUCH"}, 422, "NOSUCH"),
    ({"n_stars": 5, "preset": None, "terms": None}, 422, "choose the model"),
    ({"n_stars": 5, "min_elevation_deg": 2.0}, 422, "horizon limit"),
    ({"n_stars": 300, "min_elevation_deg": 75.0}, 422, "fewer than the 300 asked for"),
    ({"n_stars": 5, "exclude_runs": [9999]}, 422, "no calibration run with id 9999"),
])
def test_bad_runs_are_refused_with_a_plain_message(svc, body, status, words):
    r = svc.post("/calibration/runs", body)
    assert r.status_code == status, r.text
    assert words in r.json()["message"]


def test_runs_need_the_token_and_unknown_runs_are_404(svc):
    r = svc.post("/calibration/runs", {"n_stars": 5}, auth=False)
    assert r.status_code == 401
    for method, path in [("get", "/calibration/runs/9999"), ("post", "/calibration/runs/9999/cancel"),
                         ("post", "/calibration/runs/9999/fit"), ("post", "/calibration/runs/9999/start"),
                         ("post", "/calibration/runs/9999/confirm"), ("post", "/calibration/runs/9999/skip"),
                         ("post", "/calibration/runs/9999/observations/0/mask"),
                         ("get", "/calibration/runs/9999/observations")]:
        r = svc.get(path) if method == "get" else svc.post(path, {})
        assert r.status_code == 404, (path, r.text)
        assert "no calibration run with id 9999" in r.json()["message"]


# --- a planned run, cancel and carry on ----------------------------------------------------------
def test_plan_only_then_start_cancel_and_carry_on(svc):
    r = svc.post("/calibration/runs", {"n_stars": 8, "start": False, "settle_s": 1.0})
    assert r.status_code == 201, r.text
    run = r.json()
    run_id = run["id"]
    assert run["state"] == "planned" and run["progress"]["total"] == 8 and run["progress"]["done"] == 0
    # The plan: distinct stars above the minimum elevation, out of the keyhole.
    stars = run["stars"]
    assert len({s["name"] for s in stars}) == 8
    assert all(s["planned"]["el_deg"] >= 20.0 and abs(s["planned"]["b_deg"]) < 85.0 for s in stars)
    assert svc.get("/calibration/runs").json()[-1]["state"] == "planned"

    r = svc.post(f"/calibration/runs/{run_id}/start")
    assert r.status_code == 200 and r.json()["state"] == "running"
    # A second run cannot start while this one moves the mount.
    r = svc.post("/calibration/runs", {"n_stars": 5})
    assert r.status_code == 409 and f"calibration run {run_id} is running" in r.json()["message"]
    r = svc.post(f"/calibration/runs/{run_id}/start")
    assert r.status_code == 409 and "already running" in r.json()["message"]
    running = poll_run(svc, run_id, lambda r: r["progress"]["observed"] >= 2 or finished(r), "two stars")
    assert running["progress"]["current"] is not None and running["progress"]["eta_s"] is not None

    r = svc.post(f"/calibration/runs/{run_id}/cancel")
    assert r.status_code == 200, r.text
    cancelled = r.json()
    assert cancelled["state"] == "cancelled" and cancelled["message"] == "cancelled by the operator"
    kept = cancelled["progress"]["observed"]
    assert 2 <= kept < 8
    assert len(svc.get(f"/calibration/runs/{run_id}/observations").json()["points"]) == kept
    r = svc.post(f"/calibration/runs/{run_id}/cancel")
    assert r.status_code == 409 and "already cancelled" in r.json()["message"]
    settle_idle(svc)

    # Carry on: only the stars not yet done are observed.
    r = svc.post(f"/calibration/runs/{run_id}/start")
    assert r.status_code == 200, r.text
    done = poll_run(svc, run_id, finished, "the run to finish")
    assert done["state"] == "done", done["message"]
    assert done["progress"]["observed"] + done["progress"]["skipped"] == 8
    names = [p["name"] for p in svc.get(f"/calibration/runs/{run_id}/observations").json()["points"]]
    assert len(names) == len(set(names)) == done["progress"]["observed"]
    r = svc.post(f"/calibration/runs/{run_id}/start")
    assert r.status_code == 409 and "is done" in r.json()["message"]
    settle_idle(svc)


# --- masks, fit, diagnose plots, a model from the run ----------------------------------------------
def test_masks_fit_diagnose_and_model_from_a_run(svc):
    r = svc.post("/calibration/runs", {"n_stars": 14, "settle_s": 0.5})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    run = poll_run(svc, run_id, finished, "the run")
    assert run["state"] == "done", run["message"]
    n = run["progress"]["observed"]
    assert n >= 12

    fit = svc.post(f"/calibration/runs/{run_id}/fit", {}).json()
    assert fit["n"] == n and fit["n_used"] == n
    # No noise, no hidden effect: basic describes the simulated mount completely.
    assert fit["before"]["sky_rms_arcsec"] > 20.0 and fit["stats"]["psd_arcsec"] < 0.2

    r = svc.post(f"/calibration/runs/{run_id}/observations/3/mask", {"reason": "manual"})
    assert r.status_code == 200, r.text
    assert r.json()["stars"][_star_index(r.json(), 3)]["mask"] == "manual"
    assert r.json()["summary"]["n"] == n - 1
    fit = svc.post(f"/calibration/runs/{run_id}/fit", {}).json()
    assert fit["n_used"] == n - 1 and {"index": 3, "reason": "manual"} in fit["masked"]
    assert svc.post(f"/calibration/runs/{run_id}/observations/{n + 5}/mask").status_code == 404
    r = svc.post(f"/calibration/runs/{run_id}/observations/3/mask", {"reason": "because"})
    assert r.status_code == 422
    assert svc.post(f"/calibration/runs/{run_id}/observations/3/unmask").status_code == 200
    assert svc.post(f"/calibration/runs/{run_id}/fit", {}).json()["n_used"] == n

    csv = svc.get(f"/calibration/runs/{run_id}/observations", params={"format": "csv"})
    assert csv.status_code == 200 and csv.text.splitlines()[-1].count(",") >= 3

    diag = svc.post(f"/calibration/runs/{run_id}/diagnose", {}).json()
    assert diag["plots"] and "diagnosis" in diag
    for url in diag["plots"]:
        png = svc.http.get(url)
        assert png.status_code == 200 and png.headers["content-type"] == "image/png"
        assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    assert svc.get(f"/calibration/runs/{run_id}/plots/0123456789abcdef/summary.png").status_code == 404
    assert svc.get(f"/calibration/runs/{run_id}/plots/..%2F..%2Fsecret/x.png").status_code == 404

    r = svc.post(f"/calibration/runs/{run_id}/model", {"name": "from the test"})
    assert r.status_code == 201, r.text
    model = r.json()
    assert model["active"] is False and model["source"] == "fit" and model["name"] == "from the test"
    assert model["calibration_run_id"] == run_id
    assert svc.get(f"/calibration/runs/{run_id}").json()["model_id"] == model["id"]
    assert svc.get(f"/models/{model['id']}").json()["fit"]["stats"]["psd_arcsec"] < 0.2
    settle_idle(svc)


def _star_index(run: dict, seq: int) -> int:
    return next(i for i, s in enumerate(run["stars"]) if s["seq"] == seq)


# --- the manual path ----------------------------------------------------------------------------
@pytest.fixture()
def slow_clock_svc(tmp_path):
    # 10x, not 60x: between two position commands the star moves speed x 10 ms x 15"/s of sky,
    # and an exposure taken a millisecond off the middle of the hold sees part of that.
    with RunningService(tmp_path, sim_config=noiseless(), speed=10.0, sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as service:
        yield service


def test_manual_run_operator_confirms_external_camera_offsets_or_skips(slow_clock_svc):
    svc = slow_clock_svc
    r = svc.post("/calibration/runs", {"n_stars": 3, "mode": "manual", "settle_s": 0.5})
    assert r.status_code == 201, r.text
    run_id = r.json()["id"]
    waiting = lambda r: r["progress"]["current"] and r["progress"]["current"]["phase"].startswith("waiting")  # noqa: E731

    # 1st star: an external camera measured the offset; post it.
    run = poll_run(svc, run_id, waiting, "the run to wait for the operator")
    first = run["progress"]["current"]["name"]
    shot = svc.post("/camera/expose").json()
    assert shot["status"] == "OK" and shot["star"] == first
    r = svc.post(f"/calibration/runs/{run_id}/confirm", {"dx_arcsec": shot["dx_arcsec"], "dy_arcsec": shot["dy_arcsec"]})
    assert r.status_code == 200, r.text
    recorded = r.json()["recorded"]
    assert recorded["status"] == "observed" and recorded["result"]["source"] == "external camera"
    # The recorded error is the simulated mount's own, at the encoder angles.  The offset was
    # measured a moment before the confirmation: at 10x the star moves 1.5" of sky per 10 ms of
    # real time between two commands, so allow 2" for a busy machine (a sign or scale mistake
    # would be tens of arcsec).
    res = recorded["result"]
    want_dl, want_db = (float(v) for v in physics.pointing_error_arcsec(res["encoder_l_deg"], res["encoder_b_deg"],
                                                                         noiseless().errors))
    cos_b = np.cos(np.radians(res["encoder_b_deg"]))
    assert res["dl_arcsec"] * cos_b == pytest.approx(want_dl * cos_b, abs=2.0)
    assert res["db_arcsec"] == pytest.approx(want_db, abs=2.0)
    # Not waiting any more (slewing to the next star): a confirmation now is refused.
    r = svc.post(f"/calibration/runs/{run_id}/confirm", {})
    assert r.status_code == 409 and "not waiting for a confirmation" in r.json()["message"]

    # 2nd star: skipped by the operator, with a reason.
    run = poll_run(svc, run_id, lambda r: waiting(r) and r["progress"]["current"]["name"] != first, "the 2nd star")
    r = svc.post(f"/calibration/runs/{run_id}/skip", {"reason": "cloud"})
    assert r.status_code == 200 and r.json() == {"skipped": run["progress"]["current"]["name"], "reason": "cloud"}

    # 3rd star: centred by the operator (a handpad offset), confirmed with no offset.
    run = poll_run(svc, run_id, lambda r: waiting(r) and r["progress"]["current"]["index"] == 2, "the 3rd star")
    shot = svc.post("/camera/expose").json()
    cos_b = np.cos(np.radians(shot["encoder_b_deg"]))
    r = svc.post("/offset", {"dl_arcsec": shot["dx_arcsec"] / cos_b, "db_arcsec": shot["dy_arcsec"]})
    assert r.status_code == 200, r.text
    svc.wait_for(lambda s: s["state"] == "TRACKING" and s["on_target"], "the offset", max_polls=20000)
    centred = svc.post("/camera/expose").json()
    assert shot["offset_arcsec"] > 10.0 and centred["offset_arcsec"] < 1.5  # see the 2" note above
    r = svc.post(f"/calibration/runs/{run_id}/confirm")
    assert r.status_code == 200, r.text
    assert r.json()["recorded"]["result"]["source"] == "operator"

    run = poll_run(svc, run_id, finished, "the manual run to finish")
    assert run["state"] == "done"
    assert [s["status"] for s in run["stars"]] == ["observed", "skipped", "observed"]
    assert run["stars"][1]["reason"] == "cloud"
    # The centred star's error is the mount's own too.
    res = run["stars"][2]["result"]
    want_dl, want_db = (float(v) for v in physics.pointing_error_arcsec(res["encoder_l_deg"], res["encoder_b_deg"],
                                                                         noiseless().errors))
    assert res["db_arcsec"] == pytest.approx(want_db, abs=2.0)


# --- restart and resume ---------------------------------------------------------------------------
def test_a_run_survives_a_restart_and_resumes(tmp_path):
    with RunningService(tmp_path, sim_config=noiseless(), speed=SPEED, sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as first:
        run_id = first.post("/calibration/runs", {"n_stars": 10, "settle_s": 0.5}).json()["id"]
        before = poll_run(first, run_id, lambda r: r["progress"]["observed"] >= 3 or finished(r), "three stars")
        assert before["state"] == "running"
    # The service stopped mid-run: the database still says running, with the stars done so far.
    # Ten minutes later, as after a restart.
    with RunningService(tmp_path, sim_config=noiseless(), speed=SPEED,
                        sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S + 600.0) as second:
        run = second.get(f"/calibration/runs/{run_id}").json()
        assert run["state"] in ("running", "done")
        assert run["progress"]["observed"] >= before["progress"]["observed"]
        run = poll_run(second, run_id, finished, "the resumed run")
        assert run["state"] == "done", run["message"]
        assert run["progress"]["observed"] + run["progress"]["skipped"] == 10
        points = second.get(f"/calibration/runs/{run_id}/observations").json()["points"]
        names = [p["name"] for p in points]
        assert len(names) == len(set(names)) == run["progress"]["observed"]
        assert [s["seq"] for s in run["stars"] if s["status"] == "observed"] == list(range(len(points)))
