"""Shared fixtures of the Python SITL checks: built binaries, free loopback ports, a served
episode of the real `gril-sim serve` binary."""
import os
import socket
import subprocess
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
RELEASE = ROOT / "target" / "release"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def binary(name: str) -> Path:
    path = RELEASE / name
    if not path.exists():
        pytest.fail(f"{path} is missing: build with `cargo build --release --workspace --bins` first")
    return path


class Served:
    def __init__(self, args, mav_port, cam_port, log_path):
        self.mav_port = mav_port
        self.cam_port = cam_port
        self.log_path = log_path
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen(args, stdout=self.log, stderr=subprocess.STDOUT, cwd=ROOT)
        deadline = time.time() + 20
        while time.time() < deadline:
            try:
                socket.create_connection(("127.0.0.1", mav_port), timeout=0.2).close()
                # The probe connection counts as a client; the server tolerates it.
                return
            except OSError:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"gril-sim serve exited: {Path(log_path).read_text()}")
                time.sleep(0.1)
        raise RuntimeError("gril-sim serve did not open its MAVLink port")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


@pytest.fixture
def serve(tmp_path):
    started = []

    def start(*extra):
        mav, cam = free_port(), free_port()
        args = [str(binary("gril-sim")), "serve", "--mavlink", f"127.0.0.1:{mav}",
                "--camera", f"127.0.0.1:{cam}", *extra]
        s = Served(args, mav, cam, tmp_path / f"serve{len(started)}.log")
        started.append(s)
        return s

    yield start
    for s in started:
        s.stop()
