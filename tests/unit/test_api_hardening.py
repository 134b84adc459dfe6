"""The hardened API on a real HTTP server (uvicorn) and an in-memory mount: no 500 from any input.

One case per finding of the review: big ids, deep JSON, non-UTF-8 bodies, size limits, the
keep-alive connection after an error (then a stop on it), the token never in the audit log,
refused calls aggregated and rate-limited, a full disk (a fault-injected SQLite store, and a
real small tmpfs when the tests run as root), strict types and bounds, busy analyses, the
OpenAPI document's error answers, and a failed start.
"""

from __future__ import annotations

import http.client
import json
import logging
import os
import subprocess
import sys
import time
import uuid
from pathlib import Path

import jsonschema_rs
import pytest

from service.api.app import create_app
from service.api.guard import json_depth
from service.config import ServiceConfig
from tests.fake_mount import FakeMount
from tests.service_harness import FakeMountService

TOKEN = "hardening-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
CSV = "l_deg,b_deg,dl_arcsec,db_arcsec\n" + "".join(
    f"{(i * 37) % 160 - 80},{(i * 23) % 140 - 70},{(i % 7) - 3},{(i % 5) - 2}\n" for i in range(30))


def serve(tmp_path, **sections):
    # A declared solar filter: the slews here go near the zenith of the real sky at any hour.
    data = {"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
            "data_dir": str(tmp_path / "data"), "limits": {"solar_filter": True}} | sections
    return FakeMountService(ServiceConfig.model_validate(data), FakeMount(), token=TOKEN)


@pytest.fixture()
def svc(tmp_path):
    served = serve(tmp_path, api={"auth_failures_per_minute": 10000})
    try:
        yield served
    finally:
        served.close()


def audit_rows(svc, limit: int = 1000) -> list[dict]:
    r = svc.http.get("/audit", params={"limit": limit}, headers=AUTH)
    assert r.status_code == 200, r.text
    return r.json()


def assert_error(r, status: int, *words: str) -> None:
    assert r.status_code == status, (r.status_code, r.text)
    body = r.json()
    assert set(body) == {"error", "message"}, body
    for word in words:
        assert word in body["message"], body
    assert "Traceback" not in r.text


# --- ids --------------------------------------------------------------------------------------
@pytest.mark.parametrize("method, path", [
    ("GET", "/models/9223372036854775808"), ("POST", "/models/9223372036854775808/activate"),
    ("POST", "/calibration/runs/18446744073709551615/start"), ("GET", "/calibration/runs/0"),
    ("GET", "/observations/-1"), ("GET", "/calibration/runs/1/observations"),
    ("POST", "/calibration/runs/1/observations/99999999999999999999/mask"),
])
def test_ids_out_of_range_in_paths_are_client_errors(svc, method, path):
    r = svc.http.request(method, path, headers=AUTH)
    assert r.status_code in (404, 422), r.text
    assert set(r.json()) == {"error", "message"}


def test_ids_out_of_range_in_bodies_are_refused_before_any_query(svc):
    r = svc.http.post("/fit", json={"observation_set_id": 2**63, "preset": "basic"}, headers=AUTH)
    assert_error(r, 422, "observation_set_id")
    r = svc.http.post("/calibration/runs", json={"exclude_runs": [2**64 - 1], "mode": "manual"}, headers=AUTH)
    assert_error(r, 422, "exclude_runs")
    r = svc.http.post("/calibration/runs", json={"exclude_runs": list(range(1, 20001)), "mode": "manual"},
                      headers=AUTH)
    assert_error(r, 422, "exclude_runs")
    r = svc.http.post("/fit", json={"observations": CSV, "mask": list(range(30_000))}, headers=AUTH)
    assert_error(r, 422, "mask")
    r = svc.http.post("/fit", json={"observations": CSV, "mask": list(range(1_000_000))}, headers=AUTH)
    assert_error(r, 413)  # 6.9 MB: refused unread


def test_the_store_refuses_ids_it_cannot_hold(tmp_path):
    from service.errors import NotFoundError
    from service.store import Store

    with Store(tmp_path) as store:
        for bad in (2**63, 2**64, 0, -5, True, "1"):
            with pytest.raises(NotFoundError):
                store.get_model(bad)
            with pytest.raises(NotFoundError):
                store.get_calibration_run(bad)


# --- bodies -----------------------------------------------------------------------------------
@pytest.mark.parametrize("path", ["/fit", "/suggest", "/diagnose", "/slew", "/models", "/calibration/runs"])
def test_json_nested_5000_deep_is_a_422_and_the_connection_survives(svc, path):
    deep = b"[" * 5000 + b"]" * 5000
    with httpx_client(svc) as client:
        r = client.post(path, content=deep, headers=AUTH | {"content-type": "application/json"})
        assert_error(r, 422, "nests 5000 levels")
        assert client.post("/stop", headers=AUTH).status_code == 200


@pytest.mark.parametrize("path", ["/fit", "/suggest", "/diagnose", "/slew"])
def test_a_body_that_is_not_utf8_is_a_422(svc, path):
    r = svc.http.post(path, content=b'{"observations": "\xff\xfe"}', headers=AUTH | {"content-type": "application/json"})
    assert_error(r, 422, "not valid UTF-8")
    r = svc.http.post("/fit", content=b"l_deg,b_deg\n\xff", headers=AUTH | {"content-type": "text/csv"})
    assert_error(r, 422, "UTF-8")


def test_a_body_beyond_the_limit_is_a_413_and_is_not_parsed(tmp_path):
    served = serve(tmp_path, api={"max_body_bytes": 65536})
    try:
        with httpx_client(served) as client:
            r = client.post("/fit", content=b"x" * 70000, headers=AUTH | {"content-type": "text/csv"})
            assert_error(r, 413, "65536 bytes")
            # Streamed without a length: counted as it arrives.
            r = client.post("/fit", content=iter([b"y" * 40000, b"y" * 40000]),
                            headers=AUTH | {"content-type": "text/csv"})
            assert_error(r, 413)
            assert client.post("/stop", headers=AUTH).status_code == 200
    finally:
        served.close()


def test_json_depth_is_counted_without_parsing_and_ignores_brackets_in_strings():
    assert json_depth(b'{"a": [1, {"b": "[[[[\\"[["}]}') == 3
    assert json_depth(b"[" * 100 + b"]" * 100) == 100
    assert json_depth(b'"just a string"') == 0


def test_huge_numbers_in_json_are_client_errors(svc):
    r = svc.http.post("/fit", content=b'{"observations": "x", "alpha": 1' + b"0" * 5000 + b"}",
                      headers=AUTH | {"content-type": "application/json"})
    assert r.status_code == 422, r.text
    r = svc.http.post("/slew", content=b'{"l_deg": 1e999, "b_deg": 0}', headers=AUTH | {"content-type": "application/json"})
    assert r.status_code == 422, r.text


# --- one error path, and the connection after it ----------------------------------------------
def httpx_client(svc):
    import httpx

    return httpx.Client(base_url=svc.url + "/api/v1", timeout=10.0)


def test_after_a_500_the_same_keep_alive_connection_carries_a_stop(svc, monkeypatch, caplog):
    def boom(*a, **k):
        raise RuntimeError("secret internals")

    monkeypatch.setattr(svc.app.state.store, "list_models", boom)
    conn = http.client.HTTPConnection("127.0.0.1", svc.port, timeout=10)
    try:
        for _ in range(10):
            with caplog.at_level(logging.ERROR):
                caplog.clear()
                conn.request("GET", "/api/v1/models")
                first = conn.getresponse()
                body = json.loads(first.read())
            sock = conn.sock
            assert first.status == 500 and body["error"] == "internal_error" and "secret" not in json.dumps(body)
            assert first.getheader("connection") != "close"
            conn.request("POST", "/api/v1/stop", headers=AUTH)
            second = conn.getresponse()
            assert second.status == 200, second.read()
            second.read()
            assert conn.sock is sock  # the same TCP connection, not a new one
            tracebacks = [r for r in caplog.records if r.exc_info]
            assert len(tracebacks) == 1, [r.getMessage() for r in caplog.records]  # logged once
    finally:
        conn.close()
    assert svc.mount.stops >= 1


@pytest.mark.parametrize("request_args", [
    ("POST", "/slew", b'{"l_deg": 999, "b_deg": 0}', AUTH),          # 422
    ("POST", "/slew", b'{"l_deg": 1, "b_deg": 0}', {}),               # 401
    ("GET", "/models/123", None, {}),                                 # 404
    ("GET", "/no-such-route", None, {}),                              # 404
    ("PUT", "/status", None, AUTH),                                   # 405
    ("POST", "/fit", b"[" * 3000, AUTH),                              # 422 (depth)
])
def test_the_connection_stays_usable_after_any_error(svc, request_args):
    method, path, body, headers = request_args
    with httpx_client(svc) as client:
        for _ in range(3):
            r = client.request(method, path, content=body, headers=headers | {"content-type": "application/json"})
            assert 400 <= r.status_code < 500 and set(r.json()) == {"error", "message"}
            assert client.post("/stop", headers=AUTH).status_code == 200


# --- audit without secrets --------------------------------------------------------------------
def test_the_token_never_reaches_the_audit_log(svc):
    assert svc.http.post(f"/stop?token={TOKEN}").status_code == 401
    assert svc.http.post(f"/stop?access_token={TOKEN}&api_key=k1&note=hello", headers=AUTH).status_code == 200
    r = svc.http.post("/observations", headers=AUTH, json={"name": f"run {TOKEN}", "observations": CSV})
    assert r.status_code == 201, r.text
    r = svc.http.post("/slew", headers=AUTH | {"x-api-key": TOKEN}, json={"l_deg": 1.0, "b_deg": 2.0})
    assert r.status_code == 200, r.text
    rows = audit_rows(svc)
    text = json.dumps(rows)
    assert TOKEN not in text and "Bearer" not in text and "k1" not in text
    stop = next(r for r in rows if r["action"] == "POST /api/v1/stop" and r["outcome"] == "ok")
    assert "note=hello" in stop["detail"]["query"] and "[redacted]" in stop["detail"]["query"]
    assert all(len(json.dumps(r["detail"])) < 2000 for r in rows)


def test_refused_calls_are_one_row_per_client_and_minute(svc):
    for i in range(200):
        assert svc.http.post("/slew", json={"l_deg": 1, "b_deg": 2},
                             headers={"Authorization": f"Bearer wrong-{i}"}).status_code == 401
    rows = [r for r in audit_rows(svc) if r["outcome"] == "refused"]
    assert 1 <= len(rows) <= 2  # two only if the minute turned during the loop
    assert sum(r["count"] for r in rows) == 200
    assert all(r["detail"]["actions"] == {"POST /api/v1/slew": r["count"]} for r in rows)
    assert svc.mount.commands == []


def test_refused_authentication_is_rate_limited_but_the_right_token_still_stops(tmp_path):
    served = serve(tmp_path, api={"auth_failures_per_minute": 5})
    try:
        codes = [served.http.post("/slew", json={"l_deg": 1, "b_deg": 2}).status_code for _ in range(8)]
        assert codes[:5] == [401] * 5 and set(codes[5:]) == {429}, codes
        r = served.http.post("/slew", json={"l_deg": 1, "b_deg": 2})
        assert_error(r, 429, "too many refused calls")
        assert 1 <= int(r.headers["retry-after"]) <= 60
        assert served.http.post("/stop", headers=AUTH).status_code == 200
        rows = [row for row in audit_rows(served) if row["outcome"] == "refused"]
        assert sum(row["count"] for row in rows) == 9
    finally:
        served.close()


def test_audit_retention_keeps_the_newest_rows(tmp_path):
    from service.store import Store

    with Store(tmp_path) as store:
        for i in range(30):
            store.audit(who="t", action=f"POST /x/{i}", detail={}, status=200, outcome="ok")
        assert store.prune_audit(max_rows=10, max_age_days=365) == 20
        rows = store.audit_log(100)
        assert [r["action"] for r in rows] == [f"POST /x/{i}" for i in range(29, 19, -1)]
        # Counted from two days on, every row is older than a day (the stored times have
        # millisecond resolution, so "a moment ago" would depend on how fast the rows were written).
        later = time.time() + 2 * 86400.0
        assert store.prune_audit(max_rows=10, max_age_days=1.0, now_unix_s=later) == 10


def test_a_schema_1_database_is_migrated(tmp_path):
    import sqlite3

    from service.store import Store
    from service.store.db import DB_NAME

    with sqlite3.connect(tmp_path / DB_NAME) as db:
        db.executescript("CREATE TABLE audit (id INTEGER PRIMARY KEY AUTOINCREMENT, time_utc TEXT NOT NULL, "
                         "who TEXT NOT NULL, action TEXT NOT NULL, detail_json TEXT NOT NULL, status INTEGER NOT NULL, "
                         "outcome TEXT NOT NULL);"
                         "INSERT INTO audit VALUES (1, '2026-01-01T00:00:00.000Z', 'w', 'POST /old', '{}', 200, 'ok');")
    with Store(tmp_path) as store:
        assert store.audit_log(5)[0]["count"] == 1
        store.audit_refused("b1", who="c", action="refused calls", detail={}, status=401, count=3,
                            first_utc="2026-01-01T00:00:01.000Z", last_utc="2026-01-01T00:00:02.000Z")
        store.audit_refused("b1", who="c", action="refused calls", detail={}, status=401, count=7,
                            first_utc="2026-01-01T00:00:01.000Z", last_utc="2026-01-01T00:00:03.000Z")
        assert [r["count"] for r in store.audit_log(5) if r["action"] == "refused calls"] == [7]


# --- a full disk ------------------------------------------------------------------------------
def fill_database(store) -> None:
    """Fault injection that SQLite itself provides: no page beyond the current ones (SQLITE_FULL),
    and the free room in them taken by the smallest rows, so that nothing more can be written."""
    from service.errors import StoreFullError

    with store._lock:
        pages = store._db.execute("PRAGMA page_count").fetchone()[0]
        store._db.execute(f"PRAGMA max_page_count = {pages}")
    with pytest.raises(StoreFullError):
        for _ in range(100000):
            store.audit(who="", action="", detail={}, status=0, outcome="")


def free_database(store) -> None:
    with store._lock:
        store._db.execute("PRAGMA max_page_count = 1073741823")


def test_a_full_disk_is_507_commands_fail_closed_and_a_stop_always_runs(svc):
    store = svc.app.state.store
    big = [{"code": "IL", "value_arcsec": float(i)} for i in range(1, 60)]
    # Fill what the pages have left, then forbid new ones.
    fill_database(store)
    r = svc.http.post("/observations", headers=AUTH, json={"name": "fill", "observations": CSV})
    assert_error(r, 507, "disk is full")
    r = svc.http.post("/models", headers=AUTH, json={"name": "m", "terms": big[:1]})
    assert_error(r, 507)
    r = svc.http.post("/slew", headers=AUTH, json={"l_deg": 10.0, "b_deg": 5.0})
    assert_error(r, 507, "not run")
    assert svc.mount.commands[-1:] != [(10.0, 5.0)] and svc.http.get("/status").json()["target"] is None
    stops = svc.mount.stops
    r = svc.http.post("/stop", headers=AUTH)
    assert r.status_code == 200, r.text  # a stop runs whatever the disk
    assert svc.mount.stops > stops or svc.http.get("/status").json()["state"] in ("IDLE", "STOPPING")
    assert svc.app.state.audit.unwritten >= 1
    free_database(store)
    rows = audit_rows(svc)
    late = [row for row in rows if row["action"] == "POST /api/v1/stop" and row["detail"].get("stored_late")]
    assert late and late[0]["status"] == 200 and late[0]["outcome"] == "ok"
    assert svc.app.state.audit.unwritten == 0


def test_a_real_small_file_system_that_fills_up(tmp_path):
    mnt = tmp_path / "small"
    mnt.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=512k", "tmpfs", str(mnt)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a small tmpfs needs root")
    try:
        config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
                                               "data_dir": str(mnt / "data")})
        served = FakeMountService(config, FakeMount(), token=TOKEN)
        try:
            filler = mnt / "filler"
            fd = os.open(filler, os.O_WRONLY | os.O_CREAT)
            try:  # leave nothing free
                while os.write(fd, b"\0" * 4096):
                    pass
            except OSError:
                pass
            finally:
                os.close(fd)
            codes = set()
            for i in range(50):
                r = served.http.post("/observations", headers=AUTH, json={"name": f"r{i}", "observations": CSV})
                codes.add(r.status_code)
                assert r.status_code in (201, 503, 507), r.text
                if r.status_code in (503, 507):
                    break
            assert codes & {503, 507}, codes
            assert served.http.post("/stop", headers=AUTH).status_code == 200
            filler.unlink()
            assert served.http.post("/stop", headers=AUTH).status_code == 200
        finally:
            served.close()
    finally:
        subprocess.run(["umount", "-l", str(mnt)], check=False)


# --- strict types and bounds ------------------------------------------------------------------
@pytest.mark.parametrize("path, body, word", [
    ("/calibration/runs", {"settle_s": True, "mode": "manual"}, "settle_s"),
    ("/calibration/runs", {"settle_s": "45", "mode": "manual"}, "settle_s"),
    ("/calibration/runs", {"n_stars": "45", "mode": "manual"}, "n_stars"),
    ("/calibration/runs", {"n_stars": 45.5, "mode": "manual"}, "n_stars"),
    ("/models", {"name": "m", "terms": [{"code": "IL", "value_arcsec": True}]}, "value_arcsec"),
    ("/models", {"name": "m", "terms": [{"code": "NP", "value_arcsec": 1e308}]}, "value_arcsec"),
    ("/models", {"name": "m", "terms": [{"code": "NP", "value_arcsec": 4000}]}, "term NP"),
    ("/slew", {"l_deg": "10", "b_deg": 5}, "l_deg"),
    ("/slew", {}, "give a target"),
    ("/offset", {"dl_arcsec": False}, "dl_arcsec"),
    ("/fit", {"observations": CSV, "auto_mask": "yes"}, "auto_mask"),
    ("/fit", {"observations": CSV, "max_order": 2.5}, "max_order"),
])
def test_strict_types_and_bounds(svc, path, body, word):
    r = svc.http.post(path, json=body, headers=AUTH)
    assert_error(r, 422, word)


def test_an_index_term_may_be_as_large_as_the_travel(svc):
    r = svc.http.post("/models", headers=AUTH, json={"name": "zero points", "terms": [
        {"code": "IL", "value_arcsec": 40000.0}, {"code": "NP", "value_arcsec": 3600.0}]})
    assert r.status_code == 201, r.text


def test_csv_bodies_are_range_checked_with_the_line_named(svc):
    r = svc.http.post("/fit", content=CSV + "400,20,1,1\n", headers=AUTH | {"content-type": "text/csv"})
    assert_error(r, 422, "line 32", "l_deg = 400")
    r = svc.http.post("/fit", content=CSV + "40,20,500000,1\n", headers=AUTH | {"content-type": "text/csv"})
    assert_error(r, 422, "line 32", "dl_arcsec")
    r = svc.http.post("/fit?max_residual_arcsec=600000", content=CSV + "40,20,500000,1\n",
                      headers=AUTH | {"content-type": "text/csv"})
    assert r.status_code == 200, r.text


def test_an_under_determined_fit_is_refused_with_a_clear_message(svc):
    five = "l_deg,b_deg,dl_arcsec,db_arcsec\n10,20,1,2\n-30,40,3,-1\n50,-10,-2,4\n-60,-50,5,1\n20,60,0,3\n"
    r = svc.http.post("/fit", json={"observations": five, "preset": "none",
                                    "terms": "IL,IB,C,NP,ME,MA,HLSL1,HLCL1,HBSB1"},
                      headers=AUTH)
    assert_error(r, 422, "5 unmasked point(s) are too few for 9 terms")


def test_heavy_analyses_beyond_the_limit_get_429_with_retry_after(tmp_path):
    served = serve(tmp_path, api={"max_concurrent_analyses": 1, "analysis_retry_after_s": 7})
    try:
        slots = served.app.state.analysis_slots
        slots.acquire()  # a fit in progress holds the only slot
        try:
            r = served.http.post("/fit", json={"observations": CSV}, headers=AUTH)
            assert_error(r, 429, "analyses are running")
            assert r.headers["retry-after"] == "7"
        finally:
            slots.release()
        r = served.http.post("/fit", json={"observations": CSV}, headers=AUTH)
        assert r.status_code == 200, r.text
        assert slots.in_use == 0
    finally:
        served.close()


# --- the OpenAPI document ---------------------------------------------------------------------
def test_every_operation_documents_its_error_answers_with_the_error_schema(svc):
    spec = svc.root.get("/openapi.json").json()
    assert "HTTPValidationError" not in spec["components"]["schemas"]
    n = 0
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            n += 1
            for code in ("404", "422", "503"):
                assert op["responses"][code]["content"]["application/json"]["schema"] == \
                    {"$ref": "#/components/schemas/ErrorBody"}, (method, path, code)
            if op.get("security"):
                assert "401" in op["responses"] and "429" in op["responses"], (method, path)
            if method != "get":
                assert "507" in op["responses"] and "413" in op["responses"], (method, path)
    assert n >= 30


def test_bodies_the_service_refuses_are_refused_by_the_schema_too(svc):
    spec = svc.root.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]

    def schema_accepts(name, body):
        return jsonschema_rs.is_valid({**schemas[name], "components": {"schemas": schemas}}, body)

    cases = [({}, False), ({"l_deg": 1.0}, False), ({"l_deg": 1.0, "b_deg": 2.0}, True),
             ({"az_deg": 100.0, "el_deg": 40.0}, True), ({"l_deg": 1.0, "b_deg": 2.0, "az_deg": 3.0}, False),
             ({"l_deg": 1.0, "b_deg": 2.0, "az_deg": None}, True), ({"l_deg": None, "b_deg": None}, False)]
    for body, ok in cases:
        assert schema_accepts("SlewRequest", body) is ok, body
        r = svc.http.post("/slew", json=body, headers=AUTH)
        assert (r.status_code == 200) is ok, (body, r.text)
        svc.http.post("/stop", headers=AUTH)
    for body, ok in [({"name": "m"}, False), ({"name": "m", "terms": [{"code": "IL", "value_arcsec": 1.0}]}, True),
                     ({"name": "m", "terms": None, "fit": None}, False)]:
        assert schema_accepts("ModelCreate", body) is ok, body
        r = svc.http.post("/models", json=body, headers=AUTH)
        assert (r.status_code == 201) is ok, (body, r.text)


# --- start-up ---------------------------------------------------------------------------------
def run_serve(*args) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[2]))
    return subprocess.run([sys.executable, "-m", "service.cli", "serve", "--simulator", "--port", "0", *args],
                          capture_output=True, text=True, timeout=120, env=env)


def test_a_data_dir_that_is_a_file_exits_non_zero_with_one_line(tmp_path):
    path = tmp_path / "a-file"
    path.write_text("not a directory")
    out = run_serve("--data-dir", str(path))
    assert out.returncode != 0
    assert "serving" not in out.stdout and "Traceback" not in out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "is a file, not a directory" in lines[0], out.stderr


def test_a_read_only_file_system_exits_non_zero_with_one_line(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)],
                                           capture_output=True).returncode != 0:
        pytest.skip("mounting a read-only tmpfs needs root")
    try:
        out = run_serve("--data-dir", str(ro / "data"))
        assert out.returncode != 0 and "serving" not in out.stdout and "Traceback" not in out.stderr
        lines = out.stderr.strip().splitlines()
        assert len(lines) == 1 and "Read-only file system" in lines[0], out.stderr
    finally:
        subprocess.run(["umount", "-l", str(ro)], check=False)


def test_a_start_that_fails_inside_the_service_reports_one_line_and_no_traceback(tmp_path, caplog):
    import uvicorn

    from service.cli.serve import bind_socket

    data_dir = tmp_path / f"data-{uuid.uuid4().hex[:6]}"
    data_dir.write_text("a file where the data directory should be")
    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0},
                                           "data_dir": str(data_dir)})
    announced = []
    app = create_app(config, token=TOKEN, controller_socket=str(tmp_path / "none.sock"), attach_timeout_s=0.1,
                     on_ready=lambda: announced.append(1))
    sock = bind_socket("127.0.0.1", 0)
    server = uvicorn.Server(uvicorn.Config(app, log_level="error", lifespan="on", log_config=None))
    try:
        with caplog.at_level(logging.ERROR), pytest.raises(SystemExit) as info:
            server.run(sockets=[sock])
    finally:
        sock.close()
    assert info.value.code != 0 and not server.started and not announced
    assert "is a file, not a directory" in app.state.startup_error
    text = "\n".join(r.getMessage() for r in caplog.records)
    assert "Traceback" not in text and "cannot start: the data directory" in text


def test_a_protocol_command_that_ran_while_the_disk_was_full_is_kept_for_the_audit_log(tmp_path):
    import asyncio

    from service.audit import AuditRecorder
    from service.errors import StoreFullError
    from service.store import Store
    from service.telescope.mount import ProtocolTelescope

    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0},
                                           "data_dir": str(tmp_path)})
    with Store(tmp_path) as store:
        recorder = AuditRecorder(store, secrets=(TOKEN,))
        telescope = ProtocolTelescope(config, controller=lambda: None, store=lambda: store, clock=lambda: 0.0,
                                      audit_recorder=lambda: recorder)
        real_audit = store.audit

        def full(**kw):
            raise StoreFullError("the disk is full")

        store.audit = full
        asyncio.run(telescope.audit(protocol="alpaca", who="10.0.0.7", action="PUT abortslew", detail={"x": 1},
                                    error=None))
        assert recorder.unwritten == 1
        store.audit = real_audit
        asyncio.run(recorder.flush())
        row = store.audit_log(5)[0]
        assert row["action"] == "alpaca PUT abortslew" and row["status"] == 200 and row["detail"]["stored_late"]
        assert recorder.unwritten == 0
