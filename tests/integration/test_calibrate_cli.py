"""``xymount calibrate`` against a running service (real HTTP, the simulated mount over Modbus)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys

import pytest

from simulator.config import CameraConfig, SimulatorConfig
from tests.service_harness import FIXED_SKY_UTC_UNIX_S, TOKEN, RunningService

pytestmark = pytest.mark.slow

XYMOUNT = [sys.executable, "-m", "service.cli"]


def calibrate(*args, token: str | None = TOKEN, timeout_s: float = 120.0):
    env = {k: v for k, v in os.environ.items() if k != "XYMOUNT_TOKEN"}
    if token is not None:
        env["XYMOUNT_TOKEN"] = token
    return subprocess.run(XYMOUNT + ["calibrate", *args], capture_output=True, text=True, env=env,
                          timeout=timeout_s)


@pytest.fixture(scope="module")
def svc(tmp_path_factory):
    cfg = SimulatorConfig(camera=CameraConfig(noise_arcsec=0.5), seed=9)
    with RunningService(tmp_path_factory.mktemp("cli"), sim_config=cfg, speed=60.0,
                        sky_utc_unix_s=FIXED_SKY_UTC_UNIX_S) as service:
        yield service


def test_calibrate_runs_fits_suggests_saves_and_activates(svc):
    proc = calibrate("--url", svc.url, "--stars", "14", "--settle", "0.5", "--name", "cli run", "--activate")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    assert "run 1 (cli run): 14 stars" in out
    assert "run 1 done: " in out
    assert "fit: " in out and "IL " in out and "PSD" in out
    assert "suggest: " in out
    assert "saved model 1 'cli run' and activated it" in out
    # Not a terminal: one line per star on standard error.
    assert proc.stderr.count("offset") + proc.stderr.count("skipped:") == 14
    status = svc.status()
    assert status["model"] == {"id": 1, "name": "cli run"}


def test_calibrate_says_what_is_wrong(svc):
    proc = calibrate("--url", svc.url, "--stars", "5", token="wrong-token-0123456789")
    assert proc.returncode == 2
    assert "refused (401)" in proc.stderr and "bearer token" in proc.stderr
    proc = calibrate("--url", svc.url, "--stars", "5", "--terms", "NOSUCH")
    assert proc.returncode == 2 and "NOSUCH" in proc.stderr
    proc = calibrate("--url", svc.url, token=None)
    assert proc.returncode == 2 and "XYMOUNT_TOKEN" in proc.stderr
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = calibrate("--url", f"http://127.0.0.1:{port}")
    assert proc.returncode == 2 and "cannot reach the service" in proc.stderr
