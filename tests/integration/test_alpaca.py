"""ASCOM Alpaca with the real client (alpyca) against the service on the simulated mount.

Everything is real: the simulator behind Modbus TCP, the command cycle, the service's Alpaca
server on its own port, UDP discovery, and alpyca's own HTTP and discovery code.
"""

from __future__ import annotations

import math
import time

import httpx
import pytest

alpaca = pytest.importorskip("alpaca")
from alpaca import discovery, management  # noqa: E402
from alpaca.exceptions import (InvalidOperationException, InvalidValueException, NotConnectedException,  # noqa: E402
                               NotImplementedException, ParkedException, ValueNotSetException)
from alpaca.telescope import DriveRates, GuideDirections, Telescope, TelescopeAxes  # noqa: E402

from service.telescope.coords import separation_arcsec  # noqa: E402
from tests.service_harness import RunningService, fast_axes  # noqa: E402

pytestmark = pytest.mark.slow

WITHIN_ARCSEC = 5.0
_RUNNING: dict = {}  # the module's service, for the messages of failed waits


@pytest.fixture(scope="module")
def service(tmp_path_factory):
    # A link timeout that a busy test machine cannot trip: these tests are about the protocol.
    sim, axes = fast_axes()
    with RunningService(tmp_path_factory.mktemp("alpaca"), sim_config=sim, protocols=True, axes=axes,
                        link={"timeout_s": 0.25}) as svc:
        _RUNNING["service"] = svc
        yield svc
        _RUNNING.clear()


@pytest.fixture()
def scope(service):
    # On a machine busy with other work the cycle may miss the link (issue of the cycle, not of the
    # protocol): start each test from a healthy mount.
    if service.status()["state"] == "FAULT":
        service.post("/reset")
    t = Telescope(service.alpaca_address, 0)
    t.Connected = True
    if t.AtPark:
        t.Unpark()
    yield t
    t.rqs.close()


def wait(condition, what: str, timeout_s: float = 60.0, poll_s: float = 0.1):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = condition()
        if value:
            return value
        time.sleep(poll_s)
    svc = _RUNNING.get("service")
    seen = svc.status() if svc is not None else None
    raise AssertionError(f"gave up waiting for {what}; the mount: " + (
        str({k: seen.get(k) for k in ("state", "reason", "target", "offset", "model", "mount")}) if seen else "?"))


def star_above_horizon(t: Telescope, hour_angle_h: float = 1.0, dec_deg: float = 45.0) -> tuple[float, float]:
    """An apparent place an hour east or west of the meridian at Dec 45 (high in the sky at 43.8 N)."""
    return (t.SiderealTime - hour_angle_h) % 24.0, dec_deg


def slew_and_settle(t: Telescope, ra_h: float, dec_deg: float) -> None:
    if not t.Tracking:
        t.Tracking = True
    t.SlewToCoordinatesAsync(ra_h, dec_deg)
    wait(lambda: not t.Slewing, "the slew to end")


# --- discovery and management --------------------------------------------------------------------
def test_discovery_finds_the_server_and_management_lists_the_telescope(service, monkeypatch):
    monkeypatch.setattr(discovery, "port", service.protocols.discovery_port)
    found = discovery.search_ipv4(numquery=1, timeout=1)
    assert service.alpaca_address in found
    assert management.apiversions(service.alpaca_address) == [1]
    assert management.description(service.alpaca_address)["ServerName"] == "xymount"
    devices = management.configureddevices(service.alpaca_address)
    assert [(d["DeviceType"], d["DeviceNumber"]) for d in devices] == [("Telescope", 0)]
    assert devices[0]["UniqueID"]


def test_a_client_must_connect_before_reading_the_mount(service):
    t = Telescope(service.alpaca_address, 0)
    try:
        t.Connected = False
        assert t.Connected is False and t.Connecting is False
        with pytest.raises(NotConnectedException):
            t.RightAscension
        assert t.CanSlewAsync is True  # capabilities are readable before connecting
        t.Connect()
        assert t.Connected is True
        assert t.InterfaceVersion == 4
        assert t.AlignmentMode.value == 0 and t.EquatorialSystem.value == 1
        assert t.SiteLatitude == pytest.approx(43.82)
        state = {item["Name"]: item["Value"] for item in t.DeviceState}
        assert {"RightAscension", "Declination", "Altitude", "Azimuth", "Tracking", "Slewing", "AtPark",
                "IsPulseGuiding", "UTCDate", "SiderealTime"} <= set(state)
    finally:
        t.Connected = True
        t.rqs.close()


def test_capabilities_match_what_works(scope):
    assert scope.CanSlewAsync and scope.CanSync and scope.CanPark and scope.CanUnpark and scope.CanPulseGuide
    assert scope.CanSetTracking and scope.CanFindHome and scope.CanSetGuideRates
    assert scope.CanSetPark
    assert not scope.CanSyncAltAz and not scope.CanSetPierSide
    assert scope.CanSetRightAscensionRate and scope.CanSetDeclinationRate
    assert scope.CanMoveAxis(TelescopeAxes.axisPrimary) and scope.CanMoveAxis(TelescopeAxes.axisSecondary)
    assert not scope.CanMoveAxis(TelescopeAxes.axisTertiary)
    assert [r.Maximum for r in scope.AxisRates(TelescopeAxes.axisPrimary)] == [10.0]  # the axis's max_rate_deg_s
    assert [int(r) for r in scope.TrackingRates] == [0, 1, 2, 3]  # sidereal, lunar, solar, King
    with pytest.raises(NotImplementedException):
        scope.SideOfPier
    with pytest.raises(NotImplementedException):
        scope.SyncToAltAz(100.0, 40.0)


# --- slews and tracking ----------------------------------------------------------------------------
def test_slew_to_a_star_reads_back_within_5_arcsec_once_tracking(service, scope):
    ra, dec = star_above_horizon(scope)
    scope.Tracking = True
    scope.SlewToCoordinatesAsync(ra, dec)
    assert scope.Slewing is True
    wait(lambda: not scope.Slewing, "the slew to end")
    assert scope.Tracking is True
    status = service.status()
    assert status["state"] == "TRACKING" and status["target"]["kind"] == "star"  # the REST API's own path
    for _ in range(5):  # still on the star while it moves
        assert separation_arcsec(scope.RightAscension, scope.Declination, ra, dec) < WITHIN_ARCSEC
        time.sleep(0.3)
    assert scope.Altitude > 30.0
    assert abs(scope.SiderealTime - (ra + 1.0) % 24.0) < 0.01
    assert (scope.TargetRightAscension, scope.TargetDeclination) == (ra, dec)
    audit = service.get("/audit", params={"limit": 50}, headers=service.auth).json()
    slews = [a for a in audit if a["action"] == "alpaca PUT slewtocoordinatesasync"]
    assert slews and slews[0]["detail"]["protocol"] == "alpaca" and slews[0]["outcome"] == "ok"


def test_slew_to_target_needs_the_target_set(service, tmp_path):
    t = Telescope(service.alpaca_address, 0)
    t.Connected = True
    try:
        ra, dec = star_above_horizon(t, -0.5, 30.0)
        t.TargetRightAscension, t.TargetDeclination = ra, dec
        t.Tracking = True
        t.SlewToTargetAsync()
        wait(lambda: not t.Slewing, "the slew to the target to end")
        assert separation_arcsec(t.RightAscension, t.Declination, ra, dec) < WITHIN_ARCSEC
    finally:
        t.rqs.close()


def test_slewing_stays_true_for_the_settle_time(service, scope):
    ra, dec = star_above_horizon(scope, 1.0, 40.0)
    slew_and_settle(scope, ra, dec)
    scope.SlewSettleTime = 2
    try:
        assert scope.SlewSettleTime == 2
        other_ra, other_dec = star_above_horizon(scope, 1.0, 41.0)
        scope.SlewToCoordinatesAsync(other_ra, other_dec)
        wait(lambda: service.status()["state"] == "TRACKING", "arrival")
        arrived = time.monotonic()
        assert scope.Slewing is True  # settling
        wait(lambda: not scope.Slewing, "the settle time to pass", timeout_s=10.0, poll_s=0.05)
        assert time.monotonic() - arrived > 1.0
    finally:
        scope.SlewSettleTime = 0


def test_bad_values_get_ascom_errors_not_crashes(service, scope):
    scope.Tracking = True
    ra, _ = star_above_horizon(scope)
    with pytest.raises(InvalidValueException):
        scope.SlewToCoordinatesAsync(ra, 95.0)
    with pytest.raises(InvalidValueException):
        scope.SlewToCoordinatesAsync(-1.0, 40.0)
    with pytest.raises(InvalidValueException):
        scope.SlewToCoordinatesAsync(24.0, 40.0)
    with pytest.raises(InvalidValueException):  # below the horizon: the service's own limit, with its reason
        scope.SlewToCoordinatesAsync((scope.SiderealTime + 12.0) % 24.0, -60.0)
    with pytest.raises(InvalidValueException):
        scope.TargetDeclination = -91.0
    with pytest.raises(InvalidValueException):
        scope.PulseGuide(GuideDirections.guideNorth, -5)
    with pytest.raises(InvalidValueException):
        scope.MoveAxis(TelescopeAxes.axisPrimary, 50.0)  # above the axis's 10 deg/s
    assert service.status()["state"] != "FAULT"
    scope.Tracking = False
    with pytest.raises(InvalidOperationException):  # ASCOM: slewing by RA/Dec needs tracking on
        scope.SlewToCoordinatesAsync(ra, 40.0)


def test_target_values_not_set_are_reported_as_such(tmp_path):
    with RunningService(tmp_path, protocols=True) as svc:
        t = Telescope(svc.alpaca_address, 0)
        t.Connected = True
        with pytest.raises(ValueNotSetException):
            t.TargetRightAscension
        with pytest.raises(ValueNotSetException):
            t.SyncToTarget()
        t.rqs.close()


def test_abort_stops_a_slew_and_tracking_carries_on_where_it_stopped(service, scope):
    ra, dec = star_above_horizon(scope, 1.0, 45.0)
    slew_and_settle(scope, ra, dec)
    far_ra, far_dec = star_above_horizon(scope, -2.5, 20.0)
    scope.SlewToCoordinatesAsync(far_ra, far_dec)
    wait(lambda: scope.Slewing, "the slew to start", timeout_s=5.0, poll_s=0.02)
    start_ra, start_dec = scope.RightAscension, scope.Declination
    # Well under way (a degree), so the abort stops it half-way, not before it began.
    wait(lambda: separation_arcsec(scope.RightAscension, scope.Declination, start_ra, start_dec) > 3600.0,
         "the slew to get going", timeout_s=15.0, poll_s=0.02)
    scope.AbortSlew()
    wait(lambda: not scope.Slewing, "the abort to take effect", timeout_s=15.0)
    wait(lambda: scope.Tracking, "tracking to resume", timeout_s=15.0)
    stopped_ra, stopped_dec = scope.RightAscension, scope.Declination
    assert separation_arcsec(stopped_ra, stopped_dec, far_ra, far_dec) > 3600.0  # stopped short of the target
    time.sleep(1.0)
    assert separation_arcsec(scope.RightAscension, scope.Declination, stopped_ra, stopped_dec) < WITHIN_ARCSEC


def test_tracking_off_stops_and_on_tracks_where_it_points(service, scope):
    ra, dec = star_above_horizon(scope, 0.5, 50.0)
    slew_and_settle(scope, ra, dec)
    scope.Tracking = False
    wait(lambda: service.status()["state"] == "IDLE", "the mount to come to rest")
    assert scope.Tracking is False
    scope.Tracking = True
    wait(lambda: not scope.Slewing and scope.Tracking, "tracking")
    here = scope.RightAscension, scope.Declination
    time.sleep(1.0)
    assert separation_arcsec(scope.RightAscension, scope.Declination, *here) < WITHIN_ARCSEC


@pytest.mark.parametrize("rate, drift_ra_arcsec_s", [(DriveRates.driveLunar, 15.041 - 14.685),
                                                     (DriveRates.driveSolar, 15.041 - 15.0)])
def test_lunar_and_solar_rates_drift_east_of_the_stars(service, scope, rate, drift_ra_arcsec_s):
    ra, dec = star_above_horizon(scope, 1.0, 20.0)
    slew_and_settle(scope, ra, dec)
    scope.TrackingRate = rate
    try:
        assert scope.TrackingRate == rate
        wait(lambda: service.status()["state"] == "TRACKING", "on the drifting place", timeout_s=10.0)
        ra0, t0 = scope.RightAscension, time.monotonic()
        time.sleep(6.0)
        ra1, t1 = scope.RightAscension, time.monotonic()
        measured = (ra1 - ra0) * 15.0 * 3600.0 / (t1 - t0)  # RA arcsec per second
        assert measured == pytest.approx(drift_ra_arcsec_s, abs=0.1)
        assert scope.Tracking is True and scope.Slewing is False
    finally:
        scope.TrackingRate = DriveRates.driveSidereal


def test_rate_offsets_move_the_tracked_place(service, scope):
    ra, dec = star_above_horizon(scope, 1.0, 30.0)
    slew_and_settle(scope, ra, dec)
    scope.DeclinationRate = 2.0  # arcsec per SI second
    try:
        assert scope.DeclinationRate == 2.0
        wait(lambda: service.status()["state"] == "TRACKING", "on the drifting place", timeout_s=20.0)
        dec0, t0 = scope.Declination, time.monotonic()
        time.sleep(4.0)
        dec1, t1 = scope.Declination, time.monotonic()
        assert (dec1 - dec0) * 3600.0 / (t1 - t0) == pytest.approx(2.0, abs=0.2), service.status()
    finally:
        scope.DeclinationRate = 0.0


# --- guiding ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("direction, d_ra_arcsec, d_dec_arcsec", [
    (GuideDirections.guideNorth, 0.0, 15.04),
    (GuideDirections.guideSouth, 0.0, -15.04),
    (GuideDirections.guideEast, 15.04, 0.0),
    (GuideDirections.guideWest, -15.04, 0.0),
])
def test_pulse_guide_moves_the_expected_amount(service, scope, direction, d_ra_arcsec, d_dec_arcsec):
    ra, dec = star_above_horizon(scope, 1.0, 30.0)
    slew_and_settle(scope, ra, dec)
    rate = scope.GuideRateRightAscension
    assert rate == pytest.approx(7.52 / 3600.0)  # the configured guide rate (tracking.guide_rate_arcsec_s)
    ra0, dec0 = scope.RightAscension, scope.Declination
    scope.PulseGuide(direction, 2000)  # 2 s at 7.52"/s: 15.04" on the sky
    assert scope.IsPulseGuiding is True
    wait(lambda: not scope.IsPulseGuiding, "the pulse to end", timeout_s=10.0, poll_s=0.05)
    ra1, dec1 = scope.RightAscension, scope.Declination
    moved_ra = ((ra1 - ra0 + 12.0) % 24.0 - 12.0) * 15.0 * 3600.0 * math.cos(math.radians(dec0))
    moved_dec = (dec1 - dec0) * 3600.0
    assert moved_ra == pytest.approx(d_ra_arcsec, abs=1.5)
    assert moved_dec == pytest.approx(d_dec_arcsec, abs=1.5)
    assert scope.Tracking is True


def test_guide_rates_can_be_set(scope):
    before = scope.GuideRateDeclination
    scope.GuideRateDeclination = 0.003
    try:
        assert scope.GuideRateDeclination == pytest.approx(0.003)
        with pytest.raises(InvalidValueException):
            scope.GuideRateDeclination = 0.0
    finally:
        scope.GuideRateDeclination = before


# --- sync -----------------------------------------------------------------------------------------
def test_sync_records_an_observation_and_applies_the_offset(service, scope):
    ra, dec = star_above_horizon(scope, 1.5, 35.0)
    slew_and_settle(scope, ra, dec)
    before = {s["name"]: s["n"] for s in service.get("/observations").json()}.get("syncs", 0)
    # The plate solution says the telescope really points 40" north and 30" east of the star.
    true_ra = ra + 30.0 / 3600.0 / 15.0 / math.cos(math.radians(dec))
    true_dec = dec + 40.0 / 3600.0
    encoder = service.status()["encoder"]
    scope.SyncToCoordinates(true_ra, true_dec)
    assert separation_arcsec(scope.RightAscension, scope.Declination, true_ra, true_dec) < 2.0
    time.sleep(1.0)
    assert separation_arcsec(scope.RightAscension, scope.Declination, true_ra, true_dec) < WITHIN_ARCSEC
    assert scope.Tracking is True
    sets = {s["name"]: s for s in service.get("/observations").json()}
    assert sets["syncs"]["n"] == before + 1
    points = service.get(f"/observations/{sets['syncs']['id']}").json()["points"]
    point = points[-1]
    assert point["l_deg"] == pytest.approx(encoder["l_deg"], abs=0.01)  # the encoder reading at the sync
    assert math.hypot(point["dl_arcsec"] * math.cos(math.radians(point["b_deg"])), point["db_arcsec"]) \
        == pytest.approx(50.0, abs=5.0)  # 40" and 30": the error the client reported
    active = service.get("/models/active").json()
    assert "sync" in active["name"] and {t["code"] for t in active["model"]["terms"]} >= {"IL", "IB"}
    audit = service.get("/audit", params={"limit": 20}, headers=service.auth).json()
    assert any(a["action"] == "alpaca PUT synctocoordinates" and a["outcome"] == "ok" for a in audit)


def test_the_workbench_fits_a_model_from_syncs(service, scope):
    for ha, dec in ((1.0, 20.0), (-1.0, 50.0), (2.0, 60.0)):
        ra, dec = star_above_horizon(scope, ha, dec)
        slew_and_settle(scope, ra, dec)
        scope.SyncToCoordinates(ra, dec + 20.0 / 3600.0)
    set_id = {s["name"]: s["id"] for s in service.get("/observations").json()}["syncs"]
    r = service.post("/fit", json={"observation_set_id": set_id, "preset": "none", "terms": "IL,IB"})
    assert r.status_code == 200, r.text
    fit = r.json()
    assert fit["n"] >= 3 and [t["code"] for t in fit["terms"]] == ["IL", "IB"]


def test_a_wild_sync_is_refused(service, scope):
    ra, dec = star_above_horizon(scope, 1.0, 40.0)
    slew_and_settle(scope, ra, dec)
    with pytest.raises(InvalidValueException):
        scope.SyncToCoordinates((ra + 3.0) % 24.0, dec)


# --- park, home, axes ---------------------------------------------------------------------------
def test_park_refuses_motion_until_unparked(service, scope):
    ra, dec = star_above_horizon(scope)
    slew_and_settle(scope, ra, dec)
    scope.Park()
    wait(lambda: scope.AtPark, "the park to finish")
    assert scope.Slewing is False and scope.Tracking is False
    assert scope.Altitude == pytest.approx(90.0, abs=0.05)  # the default park position: the zenith
    with pytest.raises(ParkedException):
        scope.SlewToCoordinatesAsync(ra, dec)
    with pytest.raises(ParkedException):
        scope.Tracking = True
    with pytest.raises(ParkedException):
        scope.PulseGuide(GuideDirections.guideNorth, 100)
    with pytest.raises(ParkedException):
        scope.SyncToCoordinates(ra, dec)
    scope.Unpark()
    assert scope.AtPark is False
    slew_and_settle(scope, ra, dec)
    assert scope.Tracking is True


def test_find_home_and_move_axis(service, scope):
    scope.Tracking = False
    scope.FindHome()
    wait(lambda: scope.AtHome, "home", timeout_s=60.0)
    l0 = service.status()["encoder"]["l_deg"]
    scope.MoveAxis(TelescopeAxes.axisPrimary, 1.0)
    wait(lambda: service.status()["encoder"]["l_deg"] > l0 + 1.0, "the L axis to move")
    assert scope.Slewing is True
    scope.MoveAxis(TelescopeAxes.axisPrimary, 0.0)
    wait(lambda: service.status()["state"] == "IDLE", "the axis to stop")
    assert not scope.AtHome


# --- the protocol itself (raw HTTP, as any client sends it) ---------------------------------------
def test_each_client_connects_for_itself(service):
    base = f"http://{service.alpaca_address}/api/v1/telescope/0"
    with httpx.Client(timeout=10.0) as http:
        for client_id in ("501", "502"):
            http.put(f"{base}/connected", data={"Connected": "True", "ClientID": client_id}).raise_for_status()
        http.put(f"{base}/disconnect", data={"ClientID": "501"}).raise_for_status()  # e.g. NINA leaves
        assert http.get(f"{base}/connected", params={"ClientID": "501"}).json()["Value"] is False
        assert http.get(f"{base}/connected", params={"ClientID": "502"}).json()["Value"] is True
        assert http.get(f"{base}/tracking", params={"ClientID": "501"}).json()["ErrorNumber"] == 0x407
        assert http.get(f"{base}/tracking", params={"ClientID": "502"}).json()["ErrorNumber"] == 0  # PHD2 carries on
        http.put(f"{base}/disconnect", data={"ClientID": "502"}).raise_for_status()


def test_transaction_ids_casing_and_malformed_requests(service):
    base = f"http://{service.alpaca_address}/api/v1/telescope/0"
    with httpx.Client(timeout=10.0) as http:
        a = http.get(f"{base}/connected", params={"clientid": "7", "clienttransactionid": "41"}).json()
        b = http.get(f"{base}/connected", params={"ClientID": "7", "ClientTransactionID": "42"}).json()
        assert a["ClientTransactionID"] == 41 and b["ClientTransactionID"] == 42
        assert b["ServerTransactionID"] > a["ServerTransactionID"] >= 1
        assert a["ErrorNumber"] == 0 and a["ErrorMessage"] == ""
        r = http.put(f"{base}/connected", data={"connected": "true", "clientid": "7", "ClientTransactionID": "43"})
        assert r.status_code == 200 and r.json()["ErrorNumber"] == 0 and r.json()["ClientTransactionID"] == 43
        assert "Value" not in r.json()
        assert http.get(f"{base}/connected", params={"ClientTransactionID": "x"}).json()["ClientTransactionID"] == 0
        # Malformed: HTTP 400 with a plain message, nothing runs.
        r = http.put(f"{base}/slewtocoordinatesasync", data={"RightAscension": "12.0", "ClientID": "7"})
        assert r.status_code == 400 and "Declination" in r.text
        r = http.put(f"{base}/slewtocoordinatesasync", data={"RightAscension": "noon", "Declination": "10",
                                                             "ClientID": "7"})
        assert r.status_code == 400 and "not a number" in r.text
        r = http.put(f"{base}/tracking", data={"Tracking": "yes", "ClientID": "7"})
        assert r.status_code == 400
        assert http.get(f"{base}/nosuchmember").status_code == 404
        assert http.get(f"http://{service.alpaca_address}/api/v1/telescope/1/connected").status_code == 404
        assert http.put(f"{base}/rightascension", data={}).status_code == 405
        # An out-of-range value is the device's refusal: HTTP 200 with the ASCOM number.
        r = http.put(f"{base}/targetdeclination", data={"TargetDeclination": "95", "ClientID": "7"})
        assert r.status_code == 200 and r.json()["ErrorNumber"] == 0x401


def test_set_park_makes_the_current_position_the_park_position(tmp_path):
    sim, axes = fast_axes()
    with RunningService(tmp_path, sim_config=sim, protocols=True, axes=axes, link={"timeout_s": 0.25}) as svc:
        t = Telescope(svc.alpaca_address, 0)
        try:
            t.Connected = True
            assert t.CanSetPark
            assert svc.post("/slew", {"az_deg": 120.0, "el_deg": 40.0}).status_code == 200
            svc.wait_for(lambda s: s["state"] == "TRACKING", "the slew")
            with pytest.raises(InvalidOperationException):
                t.SetPark()  # refused while the mount moves
            assert svc.post("/stop").status_code == 200
            svc.wait_for(lambda s: s["state"] == "IDLE", "the stop")
            t.SetPark()
            assert svc.status()["park"]["source"] == "set"
            assert svc.post("/slew", {"az_deg": 200.0, "el_deg": 60.0}).status_code == 200
            svc.wait_for(lambda s: s["state"] == "TRACKING", "the second slew")
            t.Park()
            wait(lambda: t.AtPark, "the park to finish")
            assert t.Azimuth == pytest.approx(120.0, abs=0.05) and t.Altitude == pytest.approx(40.0, abs=0.05)
            audit = svc.get("/audit", params={"limit": 30}, headers=svc.auth).json()
            assert any(a["action"] == "alpaca PUT setpark" and a["outcome"] == "ok" for a in audit), audit
        finally:
            t.rqs.close()
