"""``xymount simulator`` and ``xymount probe`` as a user runs them: real processes, real links."""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import tty
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
EXAMPLE = ROOT / "simulator" / "data" / "example_config.json"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}


def xymount(*args: str, timeout_s: float = 20.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "service.cli", *args], capture_output=True, text=True,
                          env=ENV, cwd=ROOT, timeout=timeout_s)


def read_announcements(proc: subprocess.Popen, timeout_s: float = 15.0) -> dict[str, str]:
    """The ``simulator: LINK on ADDRESS`` lines up to ``ready`` (bounded by timeout_s)."""
    links: dict[str, str] = {}
    fd = proc.stdout.fileno()  # read the pipe unbuffered, so select() sees every byte
    pending = b""
    deadline = time.monotonic() + timeout_s
    while True:
        while b"\n" in pending:
            line, pending = pending.split(b"\n", 1)
            words = line.decode().split()
            if words[:2] == ["simulator:", "ready"]:
                return links
            if len(words) == 4 and words[2] == "on":
                links[words[1]] = words[3]
        remaining = deadline - time.monotonic()
        assert remaining > 0, "the simulator did not report ready in time"
        ready, _, _ = select.select([fd], [], [], remaining)
        assert ready, "the simulator did not report ready in time"
        chunk = os.read(fd, 4096)
        assert chunk, f"the simulator exited: {proc.stderr.read()}"
        pending += chunk


@pytest.fixture
def simulator():
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "simulator", "--modbus-tcp", "127.0.0.1:0",
                             "--serial", "pty", "--modbus-rtu", "pty", "--config", str(EXAMPLE), "--speed", "2"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=ENV, cwd=ROOT)
    try:
        yield read_announcements(proc)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            assert proc.wait(timeout=10) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.stdout.close()
            proc.stderr.close()


def test_probe_reads_the_simulator_over_every_link(simulator):
    assert set(simulator) == {"modbus-tcp", "serial", "modbus-rtu"}
    host_port = simulator["modbus-tcp"]
    assert host_port.startswith("127.0.0.1:") and int(host_port.split(":")[1]) > 0

    result = xymount("probe", "--modbus-tcp", host_port, "--json")
    assert result.returncode == 0, result.stderr
    data = json.loads(result.stdout)
    assert data["info"]["vendor"] == "xymount" and data["info"]["counts_per_rev_l"] == 1 << 26
    assert data["info"]["capabilities"] == ["star camera", "one-transaction cycle"]
    assert (data["encoders"]["l_deg"], data["encoders"]["b_deg"]) == (0.0, 0.0)
    assert "READY" in data["status"]["flags"] and data["status"]["fault"] == "NONE"
    assert data["status"]["device_time_s"] > 0  # the clock runs (twice real time)

    for option in ("--serial", "--modbus-rtu"):
        text = xymount("probe", option, simulator[option.lstrip("-")])
        assert text.returncode == 0, text.stderr
        assert "encoders   L = +0.000000 deg   B = +0.000000 deg" in text.stdout
        assert "fault NONE" in text.stdout
        assert "offers     star camera, one-transaction cycle" in text.stdout


def _one_line_failure(result: subprocess.CompletedProcess, elapsed_s: float, limit_s: float) -> str:
    assert result.returncode == 2
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith("xymount probe: ")
    assert elapsed_s < limit_s
    return lines[0]


def test_probe_fails_fast_and_clearly_when_nothing_answers():
    import socket

    with socket.socket() as sock:  # a port that was free a moment ago, now closed
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    start = time.monotonic()
    refused = xymount("probe", "--modbus-tcp", f"127.0.0.1:{port}")
    message = _one_line_failure(refused, time.monotonic() - start, 5.0)
    assert "cannot connect" in message

    master, slave = os.openpty()  # a serial line with nothing on the other end
    tty.setraw(slave)
    try:
        start = time.monotonic()
        silent = xymount("probe", "--serial", os.ttyname(slave), "--timeout", "1")
        message = _one_line_failure(silent, time.monotonic() - start, 4.0)
        assert "no reply" in message or "no answer" in message
    finally:
        os.close(master)
        os.close(slave)


def test_simulator_refuses_bad_arguments_in_one_line(tmp_path):
    bad = tmp_path / "sim.json"
    bad.write_text(json.dumps({"axes": {"L": {"max_rate_deg_s": -1}}}))
    result = xymount("simulator", "--modbus-tcp", "127.0.0.1:0", "--config", str(bad))
    assert result.returncode == 2
    assert result.stderr.strip() == f"xymount simulator: {bad}: axes.L: max_rate_deg_s must be at least 1e-06, got -1"
    none = xymount("simulator")
    assert none.returncode == 2 and "give at least one link" in none.stderr
    port = xymount("simulator", "--modbus-tcp", "localhost")
    assert port.returncode == 2 and "HOST:PORT" in port.stderr
