"""scripts/table1_groups.py joins evaluate.sh's two eval reports into one two-group Table 1."""
import runpy
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "table1_groups.py"
SHA = {"a": "a" * 64, "b": "b" * 64, "c": "c" * 64}


def eval_table(rows: list[tuple[str, str, str, str]]) -> str:
    """A table.md in the layout `gril-pilot eval` writes (src/eval/report.rs table_markdown):
    rows of (label, stationary TCR, stationary CR, file)."""
    t = ["# Closed-loop evaluation (lockstep SITL, world seed 7)", "", "10 start(s) x 5 rollout(s) ...", "",
         "| Method | stationary TCR (%) | stationary CR (%) |", "|---|---|---|"]
    t += [f"| {label} | {tcr} | {cr} |" for label, tcr, cr, _ in rows]
    t += ["", "## Details", "", "| Method | Task | Rollouts |", "|---|---|---|",
          *[f"| {label} | stationary | 50 |" for label, *_ in rows], "", "## Models", "",
          "| Method | Trajectory colour | File | Quantization | sha256 |", "|---|---|---|---|---|"]
    for i, (label, _, _, f) in enumerate(rows):
        sha = "-" if f == "expert" else f"`{SHA['abc'[i % 3]]}`"
        t.append(f"| {label} | #00c8ff | `{f}` | int8 | {sha} |")
    return "\n".join(t + ["", "![stationary](trajectories_stationary.png)"]) + "\n"


def test_the_two_groups_are_joined_and_the_two_gril_files_told_apart(tmp_path):
    (tmp_path / "offline").mkdir()
    (tmp_path / "onpolicy").mkdir()
    (tmp_path / "offline" / "table.md").write_text(eval_table([
        ("gril", "10.0 ± 4.5", "66.0 ± 9.0", "models/offline/gril_int8.onnx"),
        ("cgl", "2.0 ± 2.0", "80.0 ± 6.0", "models/offline/cgl_int8.onnx"),
        ("expert", "100.0 ± 0.0", "0.0 ± 0.0", "expert")]))
    (tmp_path / "onpolicy" / "table.md").write_text(eval_table([
        ("gril (gril_int8) #1", "60.0 ± 12.6", "26.0 ± 8.5", "models/gril_int8.onnx"),
        ("gril (gril_int8) #2", "30.0 ± 9.0", "40.0 ± 9.0", "models/onpolicy/gril_int8.onnx"),
        ("bc", "20.0 ± 7.0", "50.0 ± 9.0", "models/onpolicy/bc_int8.onnx"),
        ("gril (gril_int8) #4", "70.0 ± 12.0", "24.0 ± 8.8", "/runs/both/loop/round2/gril_int8.onnx")]))
    mod = runpy.run_path(str(SCRIPT))
    assert mod["main"](tmp_path) == 0
    lines = (tmp_path / "table.md").read_text().splitlines()
    body = [l for l in lines if l.startswith("| ") and "TCR" not in l]
    assert body[:8] == [
        "| **paper's protocol: offline, single frame (models/offline/)** | | |",
        "| GRIL | 10.0 ± 4.5 | 66.0 ± 9.0 |",
        "| BC+CGL | 2.0 ± 2.0 | 80.0 ± 6.0 |",
        "| expert (demonstrator) | 100.0 ± 0.0 | 0.0 ± 0.0 |",
        "| **on-policy protocol (DAgger rounds, context input)** | | |",
        "| GRIL, shipped (its own longer lineage) | 60.0 ± 12.6 | 26.0 ± 8.5 |",
        "| GRIL | 30.0 ± 9.0 | 40.0 ± 9.0 |",
        "| BC | 20.0 ± 7.0 | 50.0 ± 9.0 |",
    ]
    # A third GRIL file (a candidate from some loop) is neither the shipped one nor models/onpolicy's.
    assert body[8] == "| GRIL, round2/gril_int8.onnx | 70.0 ± 12.0 | 24.0 ± 8.8 |"
    assert "| onpolicy | GRIL | `models/onpolicy/gril_int8.onnx` | `bbbbbbbbbbbbbbbb...` |" in lines
    assert "| offline | expert (demonstrator) | `expert` | - |" in lines


def test_a_missing_group_or_other_columns_is_refused(tmp_path):
    (tmp_path / "offline").mkdir()
    (tmp_path / "offline" / "table.md").write_text(eval_table([("bc", "1", "2", "models/offline/bc_int8.onnx")]))
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 1 and "onpolicy/table.md is missing" in r.stderr
    (tmp_path / "onpolicy").mkdir()
    other = eval_table([("bc", "1", "2", "models/onpolicy/bc_int8.onnx")]).replace(
        "| Method | stationary TCR (%) | stationary CR (%) |", "| Method | moving TCR (%) | moving CR (%) |")
    (tmp_path / "onpolicy" / "table.md").write_text(other)
    r = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert r.returncode == 1 and "has columns" in r.stderr
    assert not (tmp_path / "table.md").exists()
