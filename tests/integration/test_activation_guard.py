"""``xymount calibrate --improve`` and the activation guard, against a running service.

Real HTTP, the simulated mount (hidden 20" tube flexure) over Modbus, SQLite on disk.  The
first-wave trap: a one-term model (TF alone, PSD tens of arcsec) activated over a good one with
no warning.  Now activation compares both models on the observations and answers 409 unless
``force``.
"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from simulator import physics
from simulator.config import CameraConfig, SimulatorConfig
from tests.service_harness import FIXED_SKY_UTC_UNIX_S, TOKEN, RunningService

pytestmark = pytest.mark.slow


def calibrate(*args, timeout_s: float = 300.0):
    env = {**os.environ, "XYMOUNT_TOKEN": TOKEN}
    return subprocess.run([sys.executable, "-m", "service.cli", "calibrate", *args], capture_output=True,
                          text=True, env=env, timeout=timeout_s)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    cfg = SimulatorConfig(errors=physics.PAPER_SIZE_ERRORS.with_(tube_flexure=20.0),
                          camera=CameraConfig(noise_arcsec=0.7), seed=5)
    # A fixed sky: on today's the chosen stars change by the hour, and on one sky in a hundred the
    # verdict of a complete model is a false alarm (at 2026-12-16T21:46Z it was, p = 0.003).
    with RunningService(tmp_path_factory.mktemp("guard"), sim_config=cfg, speed=60.0,
                        sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as service:
        yield service


def test_calibrate_improve_activates_a_model_with_the_missing_term(svc):
    proc = calibrate("--url", svc.url, "--stars", "36", "--settle", "0.5", "--name", "first light",
                     "--improve", "--activate")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "improve: from IL, IB, C, NP, ME, MA, HLSL1, HLCL1, HBSB1, HBCB1" in out
    assert "add    TF" in out and "verdict: noise" in out
    assert "and activated it" in out
    active = svc.get("/models/active").json()
    assert "TF" in [t["code"] for t in active["model"]["terms"]]


def test_a_worse_model_is_refused_with_both_psds_unless_forced(svc):
    run_id = svc.get("/calibration/runs").json()[-1]["id"]
    active_before = svc.get("/models/active").json()["id"]
    # The first-wave trap: TF alone, activated over the good model.
    r = svc.post(f"/calibration/runs/{run_id}/model", {"preset": "none", "terms": "TF", "activate": True,
                                                       "name": "TF alone"})
    assert r.status_code == 409, r.text
    message = r.json()["message"]
    assert "not activated" in message and "PSD" in message and "against" in message
    assert svc.get("/models/active").json()["id"] == active_before
    # The model was stored (not lost), only not activated; by id with force it is.
    worse = [m for m in svc.get("/models").json() if m["name"] == "TF alone"][-1]
    r = svc.post(f"/models/{worse['id']}/activate")
    assert r.status_code == 409 and "PSD" in r.json()["message"]
    r = svc.post(f"/models/{worse['id']}/activate?force=true")
    assert r.status_code == 200, r.text
    comparison = r.json()["comparison"]
    assert comparison["forced"] is True
    assert comparison["candidate_psd_arcsec"] > 3 * comparison["active_psd_arcsec"]
    # Back to the good one: better, so no force is needed.
    r = svc.post(f"/models/{active_before}/activate")
    assert r.status_code == 200, r.text
    assert r.json()["comparison"]["candidate_psd_arcsec"] < r.json()["comparison"]["active_psd_arcsec"]


def test_terms_mean_the_same_in_the_calibration_routes(svc):
    run_id = svc.get("/calibration/runs").json()[-1]["id"]
    fit = svc.post(f"/calibration/runs/{run_id}/fit", {"terms": "TF"}).json()
    codes = [t["code"] for t in fit["terms"]]
    assert codes[:10] == ["IL", "IB", "C", "NP", "ME", "MA", "HLSL1", "HLCL1", "HBSB1", "HBCB1"] and codes[-1] == "TF"
    alone = svc.post(f"/calibration/runs/{run_id}/fit", {"preset": "none", "terms": "TF"}).json()
    assert [t["code"] for t in alone["terms"]] == ["TF"]
