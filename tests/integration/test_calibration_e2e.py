"""Calibration over HTTP, end to end, on the simulated mount with a hidden effect.

Everything is real: uvicorn on an OS-chosen port and httpx; the command cycle; the Modbus TCP
driver; the simulated mount in its own thread, its clock running fast.  The simulated mount has
the paper-sized three-axis errors (~40") plus a 20" tube flexure that the ``basic`` model lacks,
and a star camera with 1" of seeded noise per axis.  The steps are the workflow of the issue:

1. a run of 46 stars with no model: the pointing error is tens of arcsec;
2. ``basic`` leaves a few arcsec; ``suggest`` names TF first, and significant;
3. ``basic`` + TF falls to the noise (the PSD of pure noise of s per axis is ~1.41 s); the
   model is saved and activated;
4. a fresh run of other stars with the model in force: the camera offsets are at the noise
   level; and tracking one star for an hour of simulated time keeps it there.

The numbers of each step are printed (``pytest -s``) and attached with ``record_property``; they
are the ones quoted in docs/calibration.md.  No wall-clock sleep waits for a condition: the
test polls the API in bounded loops, and the simulated clock drives time.
"""

from __future__ import annotations

import math
import time

import pytest

from service.calibration.catalog import find_star
from service.calibration.runs import CAMERA_ATTEMPTS, MAX_ENCODER_MOTION_ARCSEC
from service.control.targets import Sidereal
from simulator.config import CameraConfig, SimulatorConfig
from simulator.physics import PAPER_SIZE_ERRORS
from tests.service_harness import FIXED_SKY_UTC_UNIX_S, RunningService

pytestmark = pytest.mark.slow

# Simulated seconds per real second.  Each position command holds for SPEED x 10 ms of sky time,
# so a millisecond of the machine's timing jitter puts an exposure SPEED x 15 mas off the star:
# at 60x a noisy host (1-3 ms p99 wake-ups) pushed the offsets past the limits below; at 20x
# the same jitter costs a third of that.
SPEED = 20.0
NOISE_ARCSEC = 1.0
TUBE_FLEXURE_ARCSEC = 20.0
N_STARS = 46
HOUR_S = 3600.0
TRACK_SAMPLES = 31  # one exposure every 2 simulated minutes, from 0 to 60


def sim_config() -> SimulatorConfig:
    return SimulatorConfig(errors=PAPER_SIZE_ERRORS.with_(tube_flexure=TUBE_FLEXURE_ARCSEC),
                           camera=CameraConfig(noise_arcsec=NOISE_ARCSEC), seed=2011)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    # The same stars whenever the test runs (the harness's fixed sky, not today's).
    with RunningService(tmp_path_factory.mktemp("calibration"), sim_config=sim_config(), speed=SPEED,
                        sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as service:
        yield service


def wait_for_run(svc: RunningService, run_id: int, max_polls: int = 20000) -> dict:
    """Poll the run (bounded) until it is no longer running."""
    for _ in range(max_polls):
        r = svc.get(f"/calibration/runs/{run_id}")
        assert r.status_code == 200, r.text
        run = r.json()
        if run["state"] != "running":
            return run
        time.sleep(0.01)
    raise AssertionError(f"run {run_id} did not finish: {run['progress']}")


def device_time(svc: RunningService) -> float:
    return svc.status()["encoder"]["device_time_s"]


def wait_device_time(svc: RunningService, t_s: float, max_polls: int = 100000) -> None:
    for _ in range(max_polls):
        if device_time(svc) >= t_s:
            return
        time.sleep(0.01)
    raise AssertionError(f"the simulated clock did not reach {t_s} s")


def rms(values) -> float:
    values = list(values)
    return math.sqrt(sum(v * v for v in values) / len(values))


def test_calibration_finds_the_hidden_flexure_and_the_model_holds(svc, record_property):
    numbers: dict[str, float] = {}
    t_start = time.monotonic()

    def note(key: str, value: float, text: str) -> None:
        numbers[key] = value
        record_property(key, round(value, 3))
        print(f"  {text}")

    print(f"\ncalibration end to end: {N_STARS} stars, simulated clock {SPEED:g}x, paper-sized errors + "
          f"{TUBE_FLEXURE_ARCSEC:g}\" tube flexure, camera noise {NOISE_ARCSEC:g}\" per axis")

    # --- 1. a run with no model ------------------------------------------------------------------
    assert svc.status()["model"] is None
    r = svc.post("/calibration/runs", {"name": "first light", "n_stars": N_STARS, "preset": "basic"})
    assert r.status_code == 201, r.text
    plan = r.json()
    assert plan["state"] == "running" and plan["progress"]["total"] == N_STARS
    assert len({s["name"] for s in plan["stars"]}) == N_STARS
    assert min(s["planned"]["el_deg"] for s in plan["stars"]) >= 20.0
    run1 = wait_for_run(svc, plan["id"])
    assert run1["state"] == "done", run1["message"]
    p = run1["progress"]
    assert p["observed"] + p["skipped"] == N_STARS and p["observed"] >= N_STARS - 3, run1["stars"]
    for s in run1["stars"]:
        assert s["status"] == "observed" or s["reason"], s
    fit1 = svc.post(f"/calibration/runs/{plan['id']}/fit", {}).json()
    before = fit1["before"]
    print(f"step 1 (no model, run {plan['id']}: {p['observed']} stars observed, {p['skipped']} skipped, "
          f"{time.monotonic() - t_start:.1f} s real):")
    note("before_sky_rms_arcsec", before["sky_rms_arcsec"], f"RMS pointing error on the sky {before['sky_rms_arcsec']:.1f}\"")
    note("before_sigma_arcsec", before["sigma_arcsec"],
         f"paper's sigma {before['sigma_arcsec']:.1f}\" (sigma_L {before['sigma_l_arcsec']:.1f}\", "
         f"sigma_B {before['sigma_b_arcsec']:.1f}\")")
    note("before_camera_offset_rms_arcsec", run1["summary"]["offset_rms_arcsec"],
         f"RMS camera offset {run1['summary']['offset_rms_arcsec']:.1f}\"")
    assert 20.0 < before["sky_rms_arcsec"] < 100.0

    # --- 2. basic: a few arcsec left, and suggest names TF --------------------------------------
    basic = fit1["stats"]
    note("basic_psd_arcsec", basic["psd_arcsec"], f"step 2: basic ({len(fit1['terms'])} terms) PSD {basic['psd_arcsec']:.2f}\", "
         f"sky RMS {basic['sky_rms_arcsec']:.2f}\"")
    assert 2.0 < basic["psd_arcsec"] < 8.0
    sug = svc.post(f"/calibration/runs/{plan['id']}/suggest", {}).json()
    best = sug["candidates"][0]
    note("suggest_tf_psd_after_arcsec", best["psd_after_arcsec"],
         f"suggest: {best['code']} first (PSD -> {best['psd_after_arcsec']:.2f}\", p = {best['p_value']:.2g}, "
         f"significant {best['significant']}, value {best['value_arcsec']:.1f} +- {best['sigma_arcsec']:.1f}\"); "
         f"next {', '.join(c['code'] for c in sug['candidates'][1:4])}")
    assert best["code"] == "TF" and best["significant"] is True
    assert not any(c["significant"] for c in sug["candidates"][1:] if c["code"] not in best["confused_with"]) or \
        sug["candidates"][1]["psd_after_arcsec"] > best["psd_after_arcsec"]

    # --- 3. add TF: down to the noise; save and activate ------------------------------------------
    fit_tf = svc.post(f"/calibration/runs/{plan['id']}/fit", {"preset": "basic", "terms": "TF"}).json()
    tf = next(t for t in fit_tf["terms"] if t["code"] == "TF")
    psd = fit_tf["stats"]["psd_arcsec"]
    note("basic_tf_psd_arcsec", psd, f"step 3: basic + TF PSD {psd:.2f}\" (pure noise: ~{math.sqrt(2) * NOISE_ARCSEC:.2f}\"), "
         f"TF = {tf['value_arcsec']:.1f} +- {tf['sigma_arcsec']:.1f}\" (true {TUBE_FLEXURE_ARCSEC:g}\")")
    note("tf_arcsec", tf["value_arcsec"], f"paper's sigma after {fit_tf['stats']['sigma_arcsec']:.2f}\"")
    assert psd < 1.3 * math.sqrt(2) * NOISE_ARCSEC
    assert abs(tf["value_arcsec"] - TUBE_FLEXURE_ARCSEC) < 4 * tf["sigma_arcsec"] + 1.0
    r = svc.post(f"/calibration/runs/{plan['id']}/model", {"terms": "TF", "preset": "basic", "activate": True,
                                                           "name": "basic+TF from first light"})
    assert r.status_code == 201, r.text
    model = r.json()
    assert model["active"] is True and svc.status()["model"] == {"id": model["id"], "name": model["name"]}
    assert svc.get(f"/calibration/runs/{plan['id']}").json()["model_id"] == model["id"]

    # --- 4. a fresh run of other stars with the model in force ----------------------------------------
    t2 = time.monotonic()
    r = svc.post("/calibration/runs", {"name": "check", "n_stars": N_STARS, "preset": "basic", "terms": "TF",
                                       "exclude_runs": [plan["id"]]})
    assert r.status_code == 201, r.text
    plan2 = r.json()
    assert not {s["name"] for s in plan2["stars"]} & {s["name"] for s in plan["stars"]}
    run2 = wait_for_run(svc, plan2["id"])
    assert run2["state"] == "done", run2["message"]
    summary = run2["summary"]
    models_used = {s["result"]["model_id"] for s in run2["stars"] if s["status"] == "observed"}
    assert models_used == {model["id"]}
    print(f"step 4 (model {model['id']} active, run {plan2['id']}: {summary['n']} other stars, "
          f"{time.monotonic() - t2:.1f} s real):")
    note("check_camera_offset_rms_arcsec", summary["offset_rms_arcsec"],
         f"RMS camera offset {summary['offset_rms_arcsec']:.2f}\" (dx {summary['offset_rms_dx_arcsec']:.2f}\", "
         f"dy {summary['offset_rms_dy_arcsec']:.2f}\"), largest {summary['offset_max_arcsec']:.2f}\"")
    assert summary["n"] >= N_STARS - 3
    assert summary["offset_rms_arcsec"] < 1.5 * math.sqrt(2) * NOISE_ARCSEC
    assert summary["offset_max_arcsec"] < 5.0 * NOISE_ARCSEC
    check = svc.post(f"/calibration/runs/{plan2['id']}/fit", {}).json()
    note("check_fit_psd_arcsec", check["stats"]["psd_arcsec"],
         f"the same model refitted on the new stars: PSD {check['stats']['psd_arcsec']:.2f}\"")

    # --- 4b. track one star for a simulated hour --------------------------------------------------------
    star = _star_for_an_hour(svc, exclude={s["name"] for s in plan["stars"]})
    r = svc.post("/track", {"ra_deg": star.ra_deg, "dec_deg": star.dec_deg, "name": star.name,
                            "pm_ra_mas_yr": star.pm_ra_cosdec_mas_yr, "pm_dec_mas_yr": star.pm_dec_mas_yr,
                            "parallax_mas": star.parallax_mas})
    assert r.status_code == 200, r.text
    svc.wait_for(lambda s: s["state"] == "TRACKING" and s["on_target"], "the track to settle", max_polls=20000)
    t3 = time.monotonic()
    t0 = device_time(svc)
    offsets, elevations, shots, trailed = [], [], [], []
    for k in range(TRACK_SAMPLES):
        wait_device_time(svc, t0 + k * HOUR_S / (TRACK_SAMPLES - 1))
        # As a calibration run does: an exposure during which the encoders moved (the machine held
        # the controller back and the axis was catching up) is trailed, and is taken again.
        for _ in range(CAMERA_ATTEMPTS):
            e = svc.post("/camera/expose")
            assert e.status_code == 200, e.text
            shot = e.json()
            assert shot["status"] == "OK" and shot["star"] == star.name
            if shot["encoder_motion_arcsec"] <= MAX_ENCODER_MOTION_ARCSEC:
                break
            trailed.append((shot["encoder_motion_arcsec"], shot["offset_arcsec"]))
        else:
            raise AssertionError(f"{CAMERA_ATTEMPTS} exposures in a row were trailed: {trailed[-CAMERA_ATTEMPTS:]}")
        offsets.append(shot["offset_arcsec"])
        shots.append((shot["dx_arcsec"], shot["dy_arcsec"]))
        elevations.append(svc.status()["encoder"]["el_deg"])
    assert svc.status()["state"] == "TRACKING"
    print("  offsets (dx, dy): " + ", ".join(f"({dx:+.1f}, {dy:+.1f})" for dx, dy in shots))
    print(f"  {len(trailed)} trailed exposures taken again (encoder motion, offset): "
          + ", ".join(f"({moved:.1f}\", {offset:.1f}\")" for moved, offset in trailed))
    assert len(trailed) <= TRACK_SAMPLES // 3
    print(f"step 4b (tracking {star.name} for {HOUR_S / 60:g} simulated minutes, elevation "
          f"{elevations[0]:.0f} -> {elevations[-1]:.0f} deg, {time.monotonic() - t3:.1f} s real):")
    note("track_offset_rms_arcsec", rms(offsets), f"camera offset RMS {rms(offsets):.2f}\", largest {max(offsets):.2f}\" "
         f"over {len(offsets)} exposures")
    assert rms(offsets) < 1.5 * math.sqrt(2) * NOISE_ARCSEC
    assert max(offsets) < 5.0 * NOISE_ARCSEC
    print(f"  total {time.monotonic() - t_start:.1f} s real")


def _star_for_an_hour(svc: RunningService, exclude: set[str]):
    """A bright star that stays between 30 and 80 degrees of elevation for the next hour."""
    from service.calibration.catalog import bright_stars

    site = svc.config.site
    utc0 = svc.controller.time_source.utc_unix_s(svc.controller.encoder)
    for star in sorted(bright_stars(), key=lambda s: s.mag):
        if star.name in exclude or star.name.startswith("HIP"):
            continue
        target = Sidereal(star.ra_deg, star.dec_deg, site, name=star.name)
        els = [target.observed(utc0 + dt).el_deg for dt in (0.0, 1200.0, 2400.0, 3600.0, 4000.0)]
        if min(els) > 30.0 and max(els) < 80.0:
            return find_star(star.name)
    raise AssertionError("no bright star stays between 30 and 80 degrees for an hour")
