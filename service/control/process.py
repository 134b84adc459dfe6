"""Starting, finding and stopping the controller process (used by ``serve``, tests and benches).

The controller is ``xymount controller --config FILE --socket PATH`` in a process of its own and
a session of its own (so a Ctrl-C meant for ``serve`` does not reach it: ``serve`` stops it in
order, after the API).  :class:`ControllerProcess` starts it and waits until it announces
``controller: ready``; :func:`controller_answers` tells whether a controller already serves a
socket (``serve`` then re-attaches to it instead of starting another).
"""

from __future__ import annotations

import json
import os
import queue
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from service.control.scheduling import CHILD_PROCESS_OPTIONS
from service.errors import XymountError

MAX_SOCKET_PATH = 100  # sun_path holds 108 bytes on Linux


def default_socket_path(data_dir: str | os.PathLike) -> Path:
    """``<data_dir>/run/controller.sock`` (or a short path in the temporary directory when that
    is too long for a Unix socket name)."""
    path = Path(data_dir).absolute() / "run" / "controller.sock"
    if len(str(path)) <= MAX_SOCKET_PATH:
        return path
    import hashlib

    key = hashlib.sha256(str(path).encode()).hexdigest()[:16]
    return Path(tempfile.gettempdir()) / f"xymount-{os.getuid()}-{key}" / "controller.sock"


def controller_answers(path: str | os.PathLike, timeout_s: float = 0.5) -> bool:
    """True if something accepts connections on the Unix socket ``path``."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        sock.close()


class ControllerProcess:
    """The controller in a child process, for one configuration (see module docstring)."""

    def __init__(self, config, socket_path: str | os.PathLike, *, device_clock: bool = False,
                 epoch_unix_s: float | None = None, speed: float = 1.0, log_level: str = "info",
                 echo: bool = True) -> None:
        self.speed = float(speed)
        self.config = config
        self.socket_path = Path(socket_path)
        self.device_clock = device_clock
        self.epoch_unix_s = epoch_unix_s
        self.log_level = log_level
        self.echo = echo
        self.proc: subprocess.Popen | None = None
        self._lines: queue.Queue = queue.Queue()
        self._config_file: Path | None = None

    @property
    def pid(self) -> int | None:
        return None if self.proc is None else self.proc.pid

    def start(self, timeout_s: float = 30.0) -> "ControllerProcess":
        self.socket_path.parent.mkdir(parents=True, exist_ok=True)
        os.chmod(self.socket_path.parent, 0o700)
        # The token is the API's business: the controller's copy of the configuration has none.
        data = self.config.model_dump(mode="json") | {"token": None}
        self._config_file = self.socket_path.parent / "controller-config.json"
        self._config_file.write_text(json.dumps(data, indent=1), encoding="utf-8")
        cmd = [sys.executable, "-m", "service.cli", "controller", "--config", str(self._config_file),
               "--socket", str(self.socket_path), "--log-level", self.log_level]
        if self.device_clock:
            cmd.append("--device-clock")
            cmd += ["--device-clock-speed", repr(self.speed)]
            if self.epoch_unix_s is not None:
                cmd += ["--epoch-unix-s", repr(float(self.epoch_unix_s))]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.DEVNULL, text=True,
                                     **CHILD_PROCESS_OPTIONS)
        self._pump_thread = threading.Thread(target=self._pump, name="xymount-controller-output", daemon=True)
        self._pump_thread.start()
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                line = self._lines.get(timeout=max(0.0, min(0.2, deadline - time.monotonic())))
            except queue.Empty:
                line = None
            if line is not None and line.startswith("controller: ready"):
                return self
            if line is None and self.proc.poll() is not None:
                raise XymountError(f"the controller process exited at start-up (status {self.proc.returncode}); "
                                   "its log is above")
            if time.monotonic() > deadline:
                self.kill()
                raise XymountError(f"the controller process did not start within {timeout_s:g} s")

    def _pump(self) -> None:
        for line in self.proc.stdout:
            line = line.rstrip("\n")
            self._lines.put(line)
            if self.echo:
                print(f"xymount: {line}", flush=True)

    def alive(self) -> bool:
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """SIGTERM (the controller stops a moving mount and exits), then SIGKILL if it hangs."""
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5.0)
        self._close_output()
        return self.proc.returncode

    def kill(self) -> None:
        """SIGKILL: the controller dies at once, as in a crash (the drive's watchdog takes over)."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(5.0)
        self._close_output()

    def _close_output(self) -> None:
        self._pump_thread.join(5.0)  # the process is gone: its output ends
        if self.proc.stdout is not None and not self.proc.stdout.closed:
            self.proc.stdout.close()
