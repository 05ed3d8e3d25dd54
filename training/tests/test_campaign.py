"""Ray campaigns (gril_train.campaign): a campaign of 4 lockstep rollouts on a local Ray with 2
workers gives the same results.csv rows (wall times aside) as `gril-pilot eval` of the same
options; a worker killed mid-rollout is retried and its row appears once; a second run resumes
(flies nothing); an on-policy collection on Ray (workers on the shared checkout) writes the same
dataset (same id) as a local one.

Needs the `campaign` extra (ray) and the release binary (scripts/test.sh builds it first and sets
GRIL_CAMPAIGN_TEST=1, which turns a missing one into a failure instead of a skip)."""

import csv
import json
import os
import subprocess
from pathlib import Path

import pytest

from gril_train.campaign import ROOT, CampaignError, check_eval_args, default_workers, stage

REQUIRED = os.environ.get("GRIL_CAMPAIGN_TEST") == "1"
BIN = ROOT / "target" / "release" / "gril-pilot"
# Four rollouts: 2 training starts x 2 seeded headings, 10 s each, the shipped GRIL int8.
ARGS = ["--models", "models/gril_int8.onnx", "--task", "stationary", "--start-set", "train", "--starts", "2",
        "--rollouts", "2", "--heading-seed", "9000", "--max-time-s", "10"]


def _need_ray_and_binary():
    try:
        import ray  # noqa: F401
    except ImportError:
        if REQUIRED:
            pytest.fail("ray (the campaign extra) is not installed")
        pytest.skip("ray not installed (pip install -e 'training[campaign]')")
    if not BIN.is_file():
        if REQUIRED:
            pytest.fail(f"{BIN} missing")
        pytest.skip(f"{BIN} missing (cargo build --release --bins)")


def _eval(out: Path, *extra: str) -> None:
    p = subprocess.run([str(BIN), "eval", *ARGS, "--jobs", "2", "--out", str(out), *extra], cwd=ROOT,
                       capture_output=True, text=True, env={**os.environ, "RUST_LOG": "warn"})
    assert p.returncode == 0, p.stderr[-3000:]


def _rows(report: Path) -> list[dict]:
    with open(report / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    for r in rows:
        r.pop("wall_s")
    return rows


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    _need_ray_and_binary()
    out = tmp_path_factory.mktemp("campaign") / "local"
    _eval(out)
    return out


def test_campaign_rows_equal_eval_and_a_killed_worker_is_retried(reference, tmp_path):
    from gril_train.campaign import run_campaign
    out = tmp_path / "ray"
    # Rollout #1's first attempt: its Ray worker is SIGKILLed 0.5 s after its gril-pilot started.
    # That one rollout's process takes about 1.4 s here at the 112 px camera (model load, world,
    # the 10 s flight), so the kill lands while it runs.
    s = run_campaign(ARGS, out, workers=2, progress=False, kill_first_attempt_of={1}, kill_after_s=0.5)
    assert s["status"] == "assembled" and s["ray"]["cluster_cpus"] == 2
    # Per-core figures count the cores the flights ran on: the workers, at most the machine's.
    assert s["throughput"]["cores"] == min(2, os.cpu_count() or 1)
    assert [(f["index"], f["attempt"], f["error"]) for f in s["failures"]] == [(1, 0, "WorkerCrashedError")]
    assert (s["flown"], s["resumed"], s["lost"]) == (4, 0, [])
    # The workers ran the shipped copies (Ray's runtime env), not this checkout's files.
    for w in s["ray"]["workers"]:
        assert not w["code"].startswith(str(ROOT)) and not w["exe"].startswith(str(ROOT)), w
        assert w["exe"].endswith("bin/gril-pilot"), w
        # Ray's workers run at niceness 15; the flights at the campaign's own where allowed.
        if os.geteuid() == 0:
            assert w["nice"] == os.getpriority(os.PRIO_PROCESS, 0), w
    rows = _rows(out)
    assert rows == _rows(reference)
    assert len({(r["start"], r["rollout"]) for r in rows}) == len(rows) == 4
    for r in rows:
        assert (out / r["trajectory"]).read_bytes() == (reference / r["trajectory"]).read_bytes()
    assert (out / "table.md").read_text() == (reference / "table.md").read_text()
    assert (out / "trajectories_stationary.png").read_bytes() == (reference / "trajectories_stationary.png").read_bytes()
    assert len(list((out / "flightlogs").glob("*.tlog"))) == 4
    t = s["throughput"]
    assert t["simulated_s"] > 0 and t["real_time_factor"] > 0
    assert json.loads((out / "campaign.json").read_text())["status"] == "assembled"

    # Run again: every rollout has its record, nothing is flown, the report is the same.
    (out / "results.csv").unlink()
    s2 = run_campaign(ARGS, out, workers=2, progress=False)
    assert (s2["flown"], s2["resumed"], s2["failures"]) == (0, 4, [])
    assert _rows(out) == _rows(reference)
    # Other options into the same folder are refused before anything flies.
    with pytest.raises(CampaignError, match="other options"):
        run_campaign([*ARGS[:-1], "12"], out, workers=2, progress=False)


def test_collection_on_ray_writes_the_same_dataset(tmp_path):
    _need_ray_and_binary()
    from gril_train.campaign import run_campaign
    extra = ["--beta", "0.3", "--collect-note", "campaign test"]
    _eval(tmp_path / "local", "--collect", str(tmp_path / "data_local"), *extra)
    # This one with --ship shared: the workers run this checkout's binary in place.
    s = run_campaign([*ARGS, *extra], tmp_path / "ray", collect=tmp_path / "data_ray", workers=2, ship="shared",
                     progress=False)
    assert s["status"] == "assembled"
    assert {w["exe"] for w in s["ray"]["workers"]} == {str(BIN.resolve())}
    a = json.loads((tmp_path / "data_local" / "manifest.json").read_text())
    b = json.loads((tmp_path / "data_ray" / "manifest.json").read_text())
    assert a["frames"] > 100 and a["dataset_id"] == b["dataset_id"]
    assert a["episodes"] == b["episodes"]
    assert _rows(tmp_path / "local") == _rows(tmp_path / "ray")


def test_reserved_options_and_staging(tmp_path):
    for bad in (["--out", "x"], ["--jobs=2"], ["--collect", "d"], ["--rollout-index", "1"]):
        with pytest.raises(CampaignError, match="set by the campaign"):
            check_eval_args(["--models", "m.onnx", *bad])
    root = tmp_path / "repo"
    (root / "models").mkdir(parents=True)
    (root / "config").mkdir()
    (root / "models" / "a.onnx").write_bytes(b"model")
    (root / "models" / "MODELS.md").write_text("| a.onnx | 00 |\n")
    (root / "config" / "sitl.toml").write_text("")
    exe = tmp_path / "gril-pilot"
    exe.write_bytes(b"#!/bin/sh\n")
    exe.chmod(0o755)
    dest = tmp_path / "stage"
    staged = stage(exe, ["--models", "models/a.onnx,models/none.onnx", "--task", "both"], root, dest)
    assert sorted(staged) == ["bin/gril-pilot", "config/sitl.toml", "models/MODELS.md", "models/a.onnx"]
    assert (dest / "models" / "a.onnx").read_bytes() == b"model"
    with pytest.raises(CampaignError, match="absolute path"):
        stage(exe, ["--models", str(root / "models" / "a.onnx")], root, tmp_path / "stage2")


def test_local_default_flies_one_more_rollout_than_the_cores():
    # As gril-pilot eval --jobs: 3 flights on 2 cores flew 15.5x real time against 13.1x with 2.
    assert default_workers(2) == 3 and default_workers(16) == 17
    assert default_workers() == (os.cpu_count() or 1) + 1
