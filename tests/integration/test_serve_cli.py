"""``xymount serve --simulator`` as a user runs it: a child process that prints its URL and token."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys

import httpx
import pytest

pytestmark = pytest.mark.slow


def start(args, env=None):
    # Free ports for the protocol servers too: a real Alpaca or INDI server may hold the standard ones.
    args = [*args, "--alpaca-port", "0", "--alpaca-discovery-port", "0", "--indi-port", "0"]
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    lines = []
    for _ in range(20):
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line.rstrip("\n"))
        if line.startswith("xymount: token") or "token from XYMOUNT_TOKEN" in line:
            break
    return proc, lines


def stop(proc, sig=signal.SIGINT) -> tuple[int, str]:
    proc.send_signal(sig)
    try:
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, err


def test_serve_simulator_prints_url_and_a_generated_token(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XYMOUNT_TOKEN"}
    proc, lines = start(["--simulator", "--port", "0", "--data-dir", str(tmp_path / "data")], env)
    try:
        text = "\n".join(lines)
        assert re.search(r"^xymount: simulated mount on modbus-tcp://127\.0\.0\.1:\d+", text, re.M), text
        url = re.search(r"serving (http://127\.0\.0\.1:\d+)/api/v1 \(API docs: \1/docs\)", text).group(1)
        token = re.search(r"^xymount: token (\S+)$", text, re.M).group(1)
        assert len(token) >= 16 and not url.endswith(":0")
        with httpx.Client(base_url=url + "/api/v1", timeout=10) as http:
            assert http.get("/status").status_code == 200
            assert http.post("/stop").status_code == 401
            assert http.post("/stop", headers={"Authorization": f"Bearer {token}"}).status_code == 200
    finally:
        code, err = stop(proc)
        proc.stdout.close()
        proc.stderr.close()
    assert code == 0 and "xymount: stopped" in err, err
    assert (tmp_path / "data" / "xymount.sqlite3").exists()


def test_serve_takes_the_token_from_the_environment_and_does_not_print_it(tmp_path):
    env = dict(os.environ, XYMOUNT_TOKEN="from-the-environment-123")
    proc, lines = start(["--simulator", "--port", "0", "--data-dir", str(tmp_path)], env)
    try:
        assert "from-the-environment-123" not in "\n".join(lines)
        url = re.search(r"serving (\S+)/api/v1", "\n".join(lines)).group(1)
        with httpx.Client(base_url=url + "/api/v1", timeout=10) as http:
            r = http.post("/stop", headers={"Authorization": "Bearer from-the-environment-123"})
            assert r.status_code == 200
    finally:
        code, err = stop(proc, signal.SIGTERM)
        proc.stdout.close()
        proc.stderr.close()
    assert code == 0 and "xymount: stopped" in err, err


def test_serve_refuses_real_hardware_without_a_token_or_a_config(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != "XYMOUNT_TOKEN"}
    r = subprocess.run([sys.executable, "-m", "service.cli", "serve"], capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "give --config FILE for real hardware, or --simulator" in r.stderr
    config = tmp_path / "c.json"
    config.write_text('{"site": {"latitude_deg": 1, "longitude_deg": 2}}')
    r = subprocess.run([sys.executable, "-m", "service.cli", "serve", "--config", str(config)],
                       capture_output=True, text=True, env=env)
    assert r.returncode == 2 and "no API token" in r.stderr and "Traceback" not in r.stderr


def test_serve_simulator_runs_a_device_of_the_configured_mount_kind(tmp_path):
    """mount: altaz without --sim-config: the simulated device starts at the alt-az park (the
    zenith) and has the alt-az travel (azimuth 300 is L = -120 deg, beyond the X-Y device's 100)."""
    import json
    import time

    config = tmp_path / "altaz.json"
    config.write_text(json.dumps({"mount": "altaz", "site": {"latitude_deg": 43.82, "longitude_deg": 125.28,
                                                               "height_m": 250.0}}))
    env = dict(os.environ, XYMOUNT_TOKEN="altaz-simulator-token-1")
    proc, lines = start(["--simulator", "--config", str(config), "--sim-speed", "10", "--port", "0",
                         "--data-dir", str(tmp_path / "data")], env)
    try:
        url = re.search(r"serving (\S+)/api/v1", "\n".join(lines)).group(1)
        auth = {"Authorization": "Bearer altaz-simulator-token-1"}
        with httpx.Client(base_url=url + "/api/v1", timeout=10) as http:
            def wait_for(cond, what, timeout_s=120.0):
                deadline = time.monotonic() + timeout_s
                while time.monotonic() < deadline:
                    s = http.get("/status").json()
                    if cond(s):
                        return s
                    time.sleep(0.1)
                raise AssertionError(f"no {what} within {timeout_s} s: {s}")

            s = wait_for(lambda s: s["encoder"] is not None, "first reading")
            assert s["mount_kind"] == "altaz"
            assert s["encoder"]["b_deg"] == pytest.approx(89.0, abs=0.01)  # started at the alt-az park
            r = http.post("/slew", json={"az_deg": 300.0, "el_deg": 45.0}, headers=auth)
            assert r.status_code == 200, r.text
            s = wait_for(lambda s: s["state"] == "TRACKING", "settled slew")
            assert s["mount"]["az_deg"] == pytest.approx(300.0, abs=0.01)
            assert s["mount"]["el_deg"] == pytest.approx(45.0, abs=0.01)
            assert s["encoder"]["l_deg"] == pytest.approx(-120.0, abs=0.01)  # TPOINT's azimuth, 180 - A
    finally:
        code, err = stop(proc)
        proc.stdout.close()
        proc.stderr.close()
    assert code == 0, err


def _may_lower_nice_to(nice: int) -> bool:
    """Whether a process of this user may set itself to ``nice`` (root, CAP_SYS_NICE, a nice limit)."""
    code = f"import os; os.setpriority(os.PRIO_PROCESS, 0, {nice})"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def _thread_nices(pid: int) -> set[int]:
    found = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            found.add(os.getpriority(os.PRIO_PROCESS, int(tid)))
        except ProcessLookupError:
            pass
    return found


def _ignores_sigttou(pid: int) -> bool:
    with open(f"/proc/{pid}/status") as fh:
        lines = fh.read().splitlines()
    for line in lines:
        if line.startswith("SigIgn:"):
            return bool(int(line.split()[1], 16) >> (signal.SIGTTOU - 1) & 1)
    raise AssertionError(f"no SigIgn line for process {pid}")


def test_serve_keeps_its_children_in_its_session_and_steps_back_for_the_cycle(tmp_path):
    """The controller and the drive: their own process groups (Ctrl-C reaches serve alone, which
    stops them in order), serve's session (the same scheduler group), the drive at the ordinary
    nice value and the controller at cycle.nice, both never stopped for writing to the terminal;
    the API process at api.nice."""
    import json

    config = tmp_path / "nice.json"
    config.write_text(json.dumps({"site": {"latitude_deg": 43.82, "longitude_deg": 125.28}, "api": {"nice": 5}}))
    env = {k: v for k, v in os.environ.items() if k != "XYMOUNT_TOKEN"}
    args = ["--simulator", "--config", str(config), "--port", "0", "--data-dir", str(tmp_path / "data"),
            "--alpaca-port", "0", "--alpaca-discovery-port", "0", "--indi-port", "0"]
    # serve in a process group of its own, as a shell runs a foreground job.
    proc = subprocess.Popen([sys.executable, "-m", "service.cli", "serve", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env, process_group=0)
    children: list[int] = []
    err = ""
    try:
        lines = []
        for line in proc.stdout:
            lines.append(line)
            if line.startswith("xymount: token"):
                break
        text = "".join(lines)
        simulator = int(re.search(r"simulated mount on \S+ \(process (\d+),", text).group(1))
        controller = int(re.search(r"controller process (\d+) ", text).group(1))
        children = [simulator, controller]
        base = os.getpriority(os.PRIO_PROCESS, 0)
        for child in children:
            assert os.getsid(child) == os.getsid(proc.pid)
            assert os.getpgid(child) == child != os.getpgid(proc.pid)
            assert _ignores_sigttou(child)
        # The drive keeps the ordinary nice value; the controller takes cycle.nice (-10) where
        # this user may lower a nice value, and keeps the ordinary one where it may not.
        assert _thread_nices(simulator) == {base}
        assert _thread_nices(controller) == ({-10} if _may_lower_nice_to(-10) else {base})
        assert _thread_nices(proc.pid) == {max(base, 5)}
        # Ctrl-C from the terminal: SIGINT to serve's process group only.
        os.killpg(proc.pid, signal.SIGINT)
        _, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:  # a failed check: stop serve (it stops its children), then make sure
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(20)
            except subprocess.TimeoutExpired:
                proc.kill()
        left_running = []
        for child in children:  # a child left running holds serve's output pipes open
            try:
                os.kill(child, signal.SIGKILL)
                left_running.append(child)
            except ProcessLookupError:
                pass
        if not err:
            _, err = proc.communicate(timeout=20)
    assert proc.returncode == 0 and "xymount: stopped" in err, err
    assert left_running == [], "serve left its children running"  # it stops them and waits for them
