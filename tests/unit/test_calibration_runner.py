"""The calibration runner against the in-memory mount: the observation's signs, stars that set
before their turn, runs without the model, and runs that must stop (mount taken over, FAULT).

The fake mount goes exactly where it is told and its camera reports a fixed offset, so every
recorded number can be checked exactly.  The sky is fixed: the device clock's zero is
EPOCH_UNIX_S, and jumping the fake clock moves the sky.
"""

from __future__ import annotations

import asyncio
import math

import pytest

from drivers.base import FaultCode
from service.calibration.runs import CalibrationManager
from service.control.cycle import Controller, DeviceClockTime
from service.control.states import State
from service.errors import InputError, StateError
from service.pointing.geometry import MountGeometry
from service.pointing.model import PointingModel
from service.store import Store
from service.config import ServiceConfig
from tests.unit.test_control_cycle import SITE
from tests.unit.test_control_measure import EPOCH_UNIX_S, CameraFakeMount

FAKE_DX, FAKE_DY = 1.5, -2.5  # what CameraFakeMount reports


def make_config() -> ServiceConfig:
    """Fast axes (the fake mount follows any command at once), so a star takes a second or less."""
    axis = {"max_rate_deg_s": 100.0, "max_accel_deg_s2": 1000.0}
    return ServiceConfig.model_validate({
        "site": SITE, "cycle": {"rate_hz": 200.0}, "limits": {"solar_filter": True},  # any hour of the real sky
        "axes": {"L": {"min_deg": -95, "max_deg": 95, **axis}, "B": {"min_deg": -85, "max_deg": 85, **axis}}})


async def _until(condition, what: str, max_polls: int = 4000) -> None:
    for _ in range(max_polls):
        if condition():
            return
        await asyncio.sleep(0.005)
    raise AssertionError(f"gave up waiting for {what}")


class Rig:
    """A controller on the fake mount, a store in a temporary directory, and the manager."""

    def __init__(self, tmp_path) -> None:
        self.mount = CameraFakeMount()
        self.config = make_config()
        self.ctl = Controller(self.mount, self.config, time_source=DeviceClockTime(EPOCH_UNIX_S))
        self.store = Store(tmp_path)
        self.manager = CalibrationManager(self.store, self.ctl, self.config)

    async def __aenter__(self) -> "Rig":
        await self.ctl.start()
        await _until(lambda: self.ctl.encoder is not None, "the first encoder reading")
        await self.manager.start()
        return self

    async def __aexit__(self, *exc) -> None:
        await self.manager.close()
        await self.ctl.close()
        self.store.close()

    async def finished(self, run_id: int) -> dict:
        await _until(lambda: self.store.get_calibration_run(run_id)["state"] != "running", "the run to end")
        return await self.manager.describe(run_id)


def test_a_camera_run_records_true_minus_encoder(tmp_path):
    async def main():
        async with Rig(tmp_path) as rig:
            run = await rig.manager.create({"n_stars": 4, "settle_s": 0.1})
            assert run["state"] == "running"
            done = await rig.finished(run["id"])
            assert done["state"] == "done" and done["progress"]["observed"] == 4, done["message"]
            head, rows = rig.store.get_observation_set(done["observation_set_id"])
            assert head["calibration_run_id"] == run["id"] and len(rows) == 4
            for star, row in zip(done["stars"], rows):
                r = star["result"]
                # The fake mount sits exactly on the star (no model, no errors): the error is
                # the camera offset, stepped back: the axis is short of the star by dx, dy.
                assert r["encoder_l_deg"] == pytest.approx(r["star_l_deg"], abs=2e-4)
                cos_b = math.cos(math.radians(row["b_deg"]))
                sky_dl = (r["star_l_deg"] - r["encoder_l_deg"]) * 3600 * cos_b
                sky_db = (r["star_b_deg"] - r["encoder_b_deg"]) * 3600
                assert row["dl_arcsec"] * cos_b == pytest.approx(sky_dl - FAKE_DX, abs=0.01)
                assert row["db_arcsec"] == pytest.approx(sky_db - FAKE_DY, abs=0.01)
                assert row["name"] == star["name"] and r["source"] == "camera" and r["model_id"] is None
            assert done["summary"]["offset_rms_arcsec"] == pytest.approx(math.hypot(FAKE_DX, FAKE_DY))
            # Done: the mount was told to stop.
            await _until(lambda: rig.ctl.sm.state is State.IDLE, "the mount to stop")

    asyncio.run(main())


def test_stars_that_set_before_their_turn_are_skipped_with_the_reason(tmp_path):
    async def main():
        async with Rig(tmp_path) as rig:
            run = await rig.manager.create({"n_stars": 8, "settle_s": 0.1}, start=False)
            assert run["state"] == "planned"
            rig.mount.t0 -= 5 * 3600.0  # five hours later, the sky has turned by 75 degrees
            await _until(lambda: rig.ctl.encoder.device_time_s > 5 * 3600.0, "a reading after the jump")
            await rig.manager.start_run(run["id"])
            done = await rig.finished(run["id"])
            assert done["state"] == "done", done["message"]
            skipped = [s for s in done["stars"] if s["status"] == "skipped"]
            assert skipped, "some of the 8 stars should have set in five hours"
            for s in skipped:
                assert "set to elevation" in s["reason"] or "cannot be reached" in s["reason"], s["reason"]
            assert done["progress"]["observed"] + len(skipped) == 8
            assert done["summary"]["n"] == done["progress"]["observed"]

    asyncio.run(main())


def test_a_run_without_the_model_slews_with_none_and_puts_it_back(tmp_path):
    async def main():
        async with Rig(tmp_path) as rig:
            model = PointingModel(MountGeometry("xy"), ("IL", "IB"), (30.0, -20.0), name="stored")
            model_id = rig.store.add_model(model.to_json(), name="stored", mount="xy",
                                           content_hash=model.content_hash(), source="terms", activate=True)
            await rig.ctl.set_model(model, model_id, "stored")
            run = await rig.manager.create({"n_stars": 3, "settle_s": 0.1, "use_model": False})
            await _until(lambda: rig.ctl.active.model is None, "the run to remove the model")
            done = await rig.finished(run["id"])
            assert done["state"] == "done"
            assert {s["result"]["model_id"] for s in done["stars"]} == {None}
            assert rig.ctl.active.id == model_id  # restored

            # With the model: it is used and recorded; the encoders differ from the star by it.
            run = await rig.manager.create({"n_stars": 3, "settle_s": 0.1, "exclude_runs": [run["id"]]})
            done = await rig.finished(run["id"])
            assert {s["result"]["model_id"] for s in done["stars"]} == {model_id}
            r = done["stars"][0]["result"]
            assert (r["star_b_deg"] - r["encoder_b_deg"]) * 3600 == pytest.approx(-20.0, abs=0.05)

    asyncio.run(main())


def test_the_mount_taken_over_or_faulted_fails_the_run_which_can_carry_on(tmp_path):
    async def main():
        async with Rig(tmp_path) as rig:
            run = await rig.manager.create({"n_stars": 6, "settle_s": 30.0})  # long settling: time to intervene
            run_id = run["id"]
            await _until(lambda: rig.manager._live[run_id].phase == "settling", "the first star")
            await rig.ctl.slew_lb(10.0, 10.0)
            failed = await rig.finished(run_id)
            assert failed["state"] == "failed"
            assert "sent elsewhere" in failed["message"] and f"/calibration/runs/{run_id}/start" in failed["message"]

            await rig.manager.start_run(run_id)
            await _until(lambda: rig.manager._live[run_id].phase == "settling", "the star again")
            rig.mount.fault = FaultCode.DRIVE_FAULT
            failed = await rig.finished(run_id)
            assert failed["state"] == "failed" and "FAULT" in failed["message"]
            with pytest.raises(StateError, match="FAULT"):
                await rig.manager.start_run(run_id)
            rig.mount.fault = FaultCode.NONE
            await rig.ctl.reset()
            resumed = await rig.manager.start_run(run_id)
            assert resumed["state"] == "running" and resumed["message"] == "resumed after failed"
            await rig.manager.cancel(run_id)
            assert (await rig.manager.describe(run_id))["state"] == "cancelled"

    asyncio.run(main())


def test_planning_refuses_what_cannot_be_done(tmp_path):
    async def main():
        async with Rig(tmp_path) as rig:
            with pytest.raises(InputError, match="fewer than the 250 asked for"):
                await rig.manager.create({"n_stars": 250, "min_elevation_deg": 70.0})
            with pytest.raises(InputError, match="horizon limit"):
                await rig.manager.create({"n_stars": 5, "min_elevation_deg": 1.0})
            with pytest.raises(InputError, match="not valid.*XX"):
                await rig.manager.create({"n_stars": 5, "terms": "XX"})
            with pytest.raises(InputError, match="unknown run parameter"):
                await rig.manager.create({"n_stars": 5, "speed": 3})
            assert rig.store.list_calibration_runs() == []

    asyncio.run(main())


def test_camera_mode_needs_a_camera(tmp_path):
    from tests.fake_mount import FakeMount

    async def main():
        rig = Rig(tmp_path)
        rig.mount = FakeMount()
        rig.ctl = Controller(rig.mount, rig.config, time_source=DeviceClockTime(EPOCH_UNIX_S))
        rig.manager = CalibrationManager(rig.store, rig.ctl, rig.config)
        async with rig:
            with pytest.raises(InputError, match="no star camera"):
                await rig.manager.create({"n_stars": 5})
            run = await rig.manager.create({"n_stars": 3, "mode": "manual", "settle_s": 0.1})
            await _until(lambda: rig.manager._live[run["id"]].phase.startswith("waiting"), "the operator prompt")
            recorded = await rig.manager.confirm(run["id"], 0.0, 0.0)
            assert recorded["recorded"]["result"]["source"] == "operator"
            assert recorded["recorded"]["result"]["dl_arcsec"] == pytest.approx(0.0, abs=1.0)
            await rig.manager.cancel(run["id"])

    asyncio.run(main())
