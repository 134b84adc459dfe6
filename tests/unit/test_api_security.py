"""The API's gate and error mapping, on an in-memory mount: every mutating route needs the token."""

from __future__ import annotations

import re

import pytest

from service.api.app import status_for
from service.config import ServiceConfig
from service.errors import (BadFrameError, DeviceFaultError, FitError, LimitError, LinkDownError, NotFoundError,
                            RankDeficientError, StateError, StoreError, StoreFullError, XymountError)
from tests.fake_mount import FakeMount
from tests.service_harness import FakeMountService

TOKEN = "unit-test-token-abcdefghijkl"


@pytest.fixture()
def client(tmp_path):
    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
                                           "data_dir": str(tmp_path), "api": {"auth_failures_per_minute": 1000},
                                           "limits": {"solar_filter": True}})  # slews on the real sky, any hour
    mount = FakeMount()

    served = FakeMountService(config, mount, token=TOKEN)
    try:
        yield served
    finally:
        served.close()


def mutating_routes(client):
    """Every (method, path) the OpenAPI document lists that is not a read, with ids filled in."""
    spec = client.root.get("/openapi.json").json()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            if method.upper() not in {"GET", "HEAD", "OPTIONS"}:
                yield method.upper(), re.sub(r"\{[^}]+\}", "1", path), op


def test_every_mutating_route_refuses_a_missing_or_wrong_token_and_changes_nothing(client):
    routes = list(mutating_routes(client))
    assert len(routes) >= 11  # slew track offset stop reset models activate fit suggest diagnose observations
    for method, path, _ in routes:
        for headers in ({}, {"Authorization": "Bearer not-the-token-000000"}, {"Authorization": TOKEN}):
            r = client.root.request(method, path, json={"l_deg": 1.0, "b_deg": 1.0}, headers=headers)
            assert r.status_code == 401, (method, path, headers)
            assert r.json()["error"] == "unauthorized"
    assert client.mount.commands == [] and client.mount.stops == 0
    assert client.root.get("/api/v1/models").json() == []
    assert client.root.get("/api/v1/audit").status_code == 401  # the audit log needs the token too
    audit = client.root.get("/api/v1/audit", params={"limit": 1000},
                            headers={"Authorization": f"Bearer {TOKEN}"}).json()
    # Refused calls are counted per client and minute: one row (two if the minute turned meanwhile).
    assert 1 <= len(audit) <= 2 and all(a["status"] == 401 and a["outcome"] == "refused" for a in audit)
    assert sum(a["count"] for a in audit) == 3 * len(routes) + 1
    # The OpenAPI document marks them as needing the bearer token.
    for method, path, op in routes:
        assert op.get("security"), (method, path)


def test_with_the_token_calls_work_and_are_audited(client):
    auth = {"Authorization": f"Bearer {TOKEN}"}
    r = client.root.post("/api/v1/models", json={"name": "by hand", "terms": [{"code": "IL", "value_arcsec": 3.0}]},
                    headers=auth)
    assert r.status_code == 201, r.text
    r = client.root.post(f"/api/v1/models/{r.json()['id']}/activate", headers=auth)
    assert r.status_code == 200, r.text
    assert client.root.get("/api/v1/status").json()["model"]["name"] == "by hand"
    entry = client.root.get("/api/v1/audit", params={"limit": 1}, headers=auth).json()[0]
    assert entry["action"].startswith("POST /api/v1/models/") and entry["outcome"] == "ok"
    r = client.root.get("/api/v1/models/active")
    assert r.status_code == 200 and r.json()["model"]["terms"][0]["value_arcsec"] == 3.0


def test_docs_and_openapi_are_served(client):
    assert client.root.get("/docs").status_code == 200
    spec = client.root.get("/openapi.json").json()
    for path in ("/api/v1/status", "/api/v1/slew", "/api/v1/track", "/api/v1/offset", "/api/v1/stop",
                 "/api/v1/reset", "/api/v1/models", "/api/v1/models/{model_id}", "/api/v1/models/{model_id}/activate",
                 "/api/v1/models/active", "/api/v1/fit", "/api/v1/suggest", "/api/v1/diagnose",
                 "/api/v1/observations"):
        assert path in spec["paths"], path


def test_errors_map_to_status_codes_at_the_boundary():
    assert status_for(LimitError("x")) == 422
    assert status_for(RankDeficientError("x", ["A"])) == 422
    assert status_for(FitError("x")) == 422
    assert status_for(StateError("x")) == 409
    assert status_for(NotFoundError("x")) == 404
    assert status_for(LinkDownError("x")) == 503
    assert status_for(BadFrameError("x")) == 503
    assert status_for(DeviceFaultError("x")) == 503
    assert status_for(StoreError("x")) == 503
    assert status_for(StoreFullError("x")) == 507
    assert status_for(XymountError("x")) == 500


def test_an_unexpected_error_is_a_500_without_a_stack_trace(client, monkeypatch):
    def boom(*a, **k):
        raise RuntimeError("secret internals")

    monkeypatch.setattr(client.app.state.store, "list_models", boom)
    r = client.root.get("/api/v1/models")
    assert r.status_code == 500
    assert r.json() == {"error": "internal_error",
                        "message": "internal error in the service; the details are in the server log"}
    assert "secret" not in r.text and "Traceback" not in r.text


def test_the_listening_socket_is_tcp_so_asyncio_disables_nagle():
    import socket

    from service.cli.serve import bind_socket

    sock = bind_socket("127.0.0.1", 0)
    try:
        # Without proto=IPPROTO_TCP asyncio leaves Nagle on and each response waits ~40 ms.
        assert sock.proto == socket.IPPROTO_TCP and sock.getsockname()[1] > 0
    finally:
        sock.close()


def test_the_service_starts_with_the_mount_unreachable_reports_fault_and_recovers_by_reset(tmp_path):
    config = ServiceConfig.model_validate({"site": {"latitude_deg": 40.0, "longitude_deg": 10.0, "dut1_s": 0.0},
                                           "data_dir": str(tmp_path)})
    mount = FakeMount()
    mount.link_down = True

    served = FakeMountService(config, mount, token=TOKEN)
    try:
        status = None
        for _ in range(2000):  # bounded poll on the service's own state
            status = served.http.get("/status").json()
            if status["state"] == "FAULT":
                break
        assert status["state"] == "FAULT" and "link error" in status["fault"], status
        auth = {"Authorization": f"Bearer {TOKEN}"}
        r = served.http.post("/reset", headers=auth)
        assert r.status_code == 503 and "link to the mount is down" in r.json()["message"]
        mount.link_down = False
        r = served.http.post("/reset", headers=auth)
        assert r.status_code == 200, r.text
        assert served.http.get("/status").json()["state"] == "IDLE"
        assert mount.connects >= 2
    finally:
        served.close()
