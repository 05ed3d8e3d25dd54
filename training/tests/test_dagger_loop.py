"""The on-policy loop as one command (`gril_train dagger`, issue 14), reduced: the shipped GRIL
(its weights imported from models/gril_fp32.onnx) flies 2 training starts and 2 extra
training-region starts (--collect-start-set extra) in lockstep SITL with the shadow expert labelling, is fine-tuned a few steps on the tiny demonstrations + those flights,
blended half way back to its starting weights (--blend-previous), and the blend flies the next
measurement; the collections' labeller takes a --shadow-set setting. Needs the release binary (scripts/test.sh builds it first and sets
GRIL_CAMPAIGN_TEST=1, which turns a missing one into a failure instead of a skip)."""

import csv
import json
import os

import pytest
import torch

from demo_fixture import make_dataset
from gril_train.cli import main
from gril_train.dagger import ROOT
from gril_train.export import check_contract

BIN = ROOT / "target" / "release" / "gril-pilot"


def test_one_round_with_a_blend_back_to_the_previous_weights(tmp_path, monkeypatch):
    if not BIN.is_file():
        if os.environ.get("GRIL_CAMPAIGN_TEST") == "1":
            pytest.fail(f"{BIN} missing")
        pytest.skip(f"{BIN} missing (cargo build --release --bins)")
    monkeypatch.setenv("RUST_LOG", "warn")
    demos = make_dataset(tmp_path / "demos", n_episodes=4, n_frames=6, size=96, seed=0, with_failed=False)
    imp = tmp_path / "import"
    assert main(["import-onnx", str(ROOT / "models" / "gril_fp32.onnx"), "--data", str(demos), "--out", str(imp),
                 "--calib-frames", "16"]) == 0
    loop = tmp_path / "loop"
    sets = ["train.batch_size=8", "train.max_val_samples=16", "train.progress=false", "quant.calibration_frames=8",
            "quant.compare_frames=8", f"data.cache_dir={tmp_path / 'cache'}",
            "model.context=turn_memory+body_velocity", "model.context_gain=8"]
    assert main(["dagger", "--demos", str(demos), "--out", str(loop), "--rounds", "1",
                 "--round0-model", str(ROOT / "models" / "gril_int8.onnx"), "--round0-init", str(imp / "best.pt"),
                 "--starts", "2", "--measure-rollouts", "1", "--mixed-rollouts", "1", "--collect-start-set", "extra",
                 "--collect-starts", "2", "--budget", "16",
                 "--jobs", "2", "--search-rule", "turn-memory", "--max-time-s", "12", "--blend-previous", "0.5",
                 "--shadow-set", "expert.cruise_speed_mps=3.5",
                 *[x for s in sets for x in ("--set", s)]]) == 0
    with open(loop / "dagger.csv", newline="") as f:
        rows = {r["round"]: r for r in csv.DictReader(f)}
    assert set(rows) == {"0", "1"}
    for r in rows.values():
        assert r["train_rollouts"] == "2"
        assert 0.0 <= float(r["train_reached_pct"]) <= 100.0
    assert int(rows["0"]["onpolicy_frames"]) > 100  # 2 + 2 flights of up to 12 s at 15 Hz
    # The mixed collection flew the world's extra training-region starts, not the training ones.
    mixed = json.loads((loop / "round1" / "mixed" / "manifest.json").read_text())
    assert mixed["collection"]["start_set"] == "extra" and mixed["collection"]["starts"] == 2
    assert len(mixed["episodes"]) == 2
    # --shadow-set reaches every collection's labeller, and its episodes record it.
    for kind in ("onpolicy", "mixed"):
        d = loop / "round1" / kind
        ep = json.loads((d / "manifest.json").read_text())["episodes"][0]["dir"]
        meta = json.loads((d / ep / "meta.json").read_text())
        assert meta["expert"]["expert"]["cruise_speed_mps"] == 3.5
        assert meta["collection"]["extra"]["info"]["shadow_set"] == [["expert.cruise_speed_mps", 3.5]]
    report = json.loads((loop / "round1" / "mixed_report" / "config.json").read_text())
    assert report["start_set"] == "extra"
    blend = json.loads((loop / "round1" / "blend" / "gril.json").read_text())
    members = blend["init"]["blend"]
    assert [m["weight"] for m in members] == [0.5, 0.5]
    assert members[0]["path"] == str((imp / "best.pt").resolve())
    assert members[1]["path"].endswith("round1/runs/gril_round1/best.pt")
    # The round-1 model that flew the next measurement is the blend, and it is half way between.
    assert rows["1"]["model"].endswith("round1/blend/gril_int8.onnx")
    assert rows["1"]["model_sha256"] == blend["files"]["gril_int8.onnx"]
    with open(loop / "round2" / "measure" / "results.csv", newline="") as f:
        assert len(list(csv.DictReader(f))) == 2
    meta = check_contract(loop / "round1" / "blend" / "gril_int8.onnx", "gril", "int8")
    assert meta["gril.context"] == "turn_memory+body_velocity"
    s0 = torch.load(imp / "best.pt", weights_only=True)["state_dict"]
    s1 = torch.load(members[1]["path"], weights_only=True)["state_dict"]
    sb = torch.load(blend["checkpoint"], weights_only=True)["state_dict"]
    k = "action_head.0.weight"
    assert not torch.equal(s0[k], s1[k])
    torch.testing.assert_close(sb[k], 0.5 * (s0[k] + s1[k]), rtol=1e-5, atol=1e-6)
