"""pymavlink (a MAVLink client nobody here wrote) flies the real `gril-sim serve` binary:
heartbeat, GUIDED_NOGPS, arm, SET_ATTITUDE_TARGET climb seen in LOCAL_POSITION_NED, and a mixed
rate-bit type_mask ignored as ArduCopter does. The checks live in sim/tests/pymavlink_interop.py."""
import subprocess
import sys
import urllib.request

from conftest import ROOT

SCRIPT = ROOT / "sim" / "tests" / "pymavlink_interop.py"


def test_pymavlink_flies_gril_sim(serve):
    s = serve("--speedup", "4")
    r = subprocess.run([sys.executable, str(SCRIPT), "--url", f"tcp:127.0.0.1:{s.mav_port}", "--speedup", "4"],
                       capture_output=True, text=True, timeout=120)
    print(r.stdout, r.stderr)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "PASS" in r.stdout


def test_camera_stream_serves_jpeg_with_timestamps(serve):
    s = serve()
    with urllib.request.urlopen(f"http://127.0.0.1:{s.cam_port}/snapshot.jpg", timeout=10) as resp:
        body = resp.read()
        assert resp.headers["Content-Type"] == "image/jpeg"
        assert float(resp.headers["X-Timestamp"]) >= 0.0
        assert int(resp.headers["X-Frame-Seq"]) >= 0
    assert body[:2] == b"\xff\xd8", "not a JPEG"
    with urllib.request.urlopen(f"http://127.0.0.1:{s.cam_port}/stream", timeout=10) as resp:
        assert resp.headers["Content-Type"].startswith("multipart/x-mixed-replace; boundary=")
        chunk = resp.read(60000)
        assert chunk.count(b"X-Frame-Seq:") >= 2, "the stream should carry several frames"
