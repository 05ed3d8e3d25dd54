"""On-policy training (DAgger, Ross et al. 2011) of one method, as one resumable command.

Round 0 is the offline model (trained on the demonstrations only; by default the shipped one).
Round r >= 1:

1. **measure**: the round r-1 model flies the 24 *training* starts (pure policy, seeded headings
   fixed over the rounds, seeded winds) in lockstep SITL through the pilot's real code path
   (``gril-pilot eval --start-set train``); the shadow expert labels every frame it saw
   (``--collect``): these flights give both the closed-loop figure of the round r-1 model and
   on-policy data;
2. **collect** (when ``--mixed-rollouts`` > 0): more flights of the same model from the training
   starts at other headings (or, with ``--collect-start-set extra``, from the world's extra
   training-region starts: more start geometries), the expert flying a frame with probability
   ``beta0 ** r`` and whenever a tree is closer than ``--takeover-clearance-m``;
3. **train**: the demonstrations plus every on-policy set so far (each repeated ``--weight``
   times), fine-tuned from the round r-1 weights (round 1: from scratch, or from ``--init``),
   exported and quantized (``gril_train build``).

With ``--blend-previous A`` < 1 a round's model is not the fine-tune itself but the weighted
average of its weights and the weights it started from, A of the fine-tune and 1 - A of the
previous round (WiSE-FT, ``gril_train blend``): the fine-tune's step toward the new labels is
taken only part of the way.

``--search-rule turn-memory`` makes the shadow expert label the search as a steady turn the way
the pilot last turned (its turn-memory context), not the demonstrations' sweeps the short way.
``--round0-init`` takes a ``best.pt``; ``gril_train import-onnx`` makes one from a shipped
``*_fp32.onnx``. With ``--set data.height_px=H --set data.width_px=W`` the loop continues at another
input size from a ``--round0-init`` of the old one (the heads' first layers resampled, see
``train._resample_for_input``); ``--round1-budget`` gives that first fine-tune more steps.

Every round's model, data size, stage wall times and training-start success go to
``<out>/dagger.csv`` (plotted to ``dagger.png``). The evaluation starts are never flown here.
A finished stage (its output folder holds its manifest / model) is not run again, so the command
resumes where it stopped.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from .pipeline import sha256_file

ROOT = Path(__file__).resolve().parents[3]
CSV_COLUMNS = ["round", "model", "model_sha256", "train_rollouts", "train_reached_pct", "train_collision_pct",
               "train_timeout_pct", "onpolicy_frames", "onpolicy_frames_total", "expert_frames", "measure_s",
               "collect_s", "train_s", "beta", "takeover_clearance_m", "weight", "sample_budget"]


def outcome_rates(results_csv: Path) -> dict:
    """Reached / collision / timeout rates (%) over all rollouts of an eval's results.csv."""
    with open(results_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    n = len(rows)
    if n == 0:
        raise RuntimeError(f"{results_csv}: no rollouts")
    count = lambda w: sum(1 for r in rows if r["outcome"] == w)  # noqa: E731
    return {"rollouts": n, "reached": 100.0 * count("reached") / n, "collision": 100.0 * count("collision") / n,
            "timeout": 100.0 * count("timeout") / n}


def manifest_frames(root: Path) -> tuple[int, int]:
    m = json.loads((root / "manifest.json").read_text())
    return int(m["frames"]), sum(int(e.get("expert_frames", 0)) for e in m["episodes"])


def run(cmd: list[str], log_path: Path) -> float:
    """Runs ``cmd`` with its output appended to ``log_path``; returns its wall time; raises on failure."""
    t0 = time.perf_counter()
    log_path.parent.mkdir(parents=True, exist_ok=True)
    with open(log_path, "a") as log:
        log.write("$ " + " ".join(cmd) + "\n")
        log.flush()
        p = subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, cwd=ROOT)
    if p.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[:3])} ... failed ({p.returncode}); see {log_path}")
    return time.perf_counter() - t0


def fly(args, model: Path, sha: str, out: Path, data: Path, rollouts: int, heading_seed: int, beta: float,
        takeover_m: float, note: str, log: Path, start_set: str = "train", starts: int | None = None) -> float:
    """Flies ``model`` from starts ``0..starts`` of ``start_set`` (default: the ``--starts``
    training starts) with the shadow expert collecting into ``data``."""
    cmd = [str(args.pilot), "eval", "--models", str(model), "--sha256", sha, "--task", args.task,
           "--start-set", start_set, "--starts", str(args.starts if starts is None else starts),
           "--rollouts", str(rollouts),
           "--heading-seed", str(heading_seed), "--seed", str(args.world_seed), "--jobs", str(args.jobs),
           "--no-gaze-strips", "--out", str(out), "--collect", str(data), "--beta", str(beta),
           "--takeover-clearance-m", str(takeover_m), "--collect-note", note, "--search-rule", args.search_rule,
           "--max-time-s", str(args.max_time_s), "--camera-px", str(args.camera_px)]
    for kv in args.shadow_set:
        cmd += ["--shadow-set", kv]
    return run(cmd, log)


def plot(csv_path: Path, png_path: Path, method: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    with open(csv_path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["train_reached_pct"]]
    if not rows:
        return
    r = [int(x["round"]) for x in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(r, [float(x["train_reached_pct"]) for x in rows], "o-", label="reached")
    ax.plot(r, [float(x["train_collision_pct"]) for x in rows], "s--", label="collision")
    ax.set_xlabel("DAgger round (model)")
    ax.set_xticks(r)
    ax.set_ylabel("% of rollouts, training starts")
    ax.set_ylim(-2, 102)
    ax.set_title(f"{method}: closed loop on the training starts")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=110)
    plt.close(fig)


def write_row(csv_path: Path, row: dict) -> None:
    """Writes (or updates) the row of ``row["round"]``; keys ``row`` lacks keep their earlier value
    (a resumed loop does not re-run finished stages, so it has no new time for them)."""
    rows, old = [], {}
    if csv_path.is_file():
        with open(csv_path, newline="") as f:
            for r in csv.DictReader(f):
                if r["round"] == str(row["round"]):
                    old = r
                else:
                    rows.append(r)
    rows.append({k: row[k] if k in row else old.get(k, "") for k in CSV_COLUMNS})
    rows.sort(key=lambda r: int(r["round"]))
    with open(csv_path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_COLUMNS)
        w.writeheader()
        w.writerows(rows)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gril_train dagger", description=__doc__.split("\n\n")[0])
    ap.add_argument("--method", default="gril", choices=["gril", "bc", "agil", "cgl"])
    ap.add_argument("--demos", required=True, help="offline demonstrations (gril-sim demos)")
    ap.add_argument("--out", required=True, help="loop folder (resumable)")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--round0-model", default=None,
                    help="int8 ONNX of round 0 (default models/<method>_int8.onnx, the offline model)")
    ap.add_argument("--round0-init", default=None,
                    help="best.pt to fine-tune round 1 from (default: train round 1 from scratch)")
    ap.add_argument("--task", default="stationary")
    ap.add_argument("--starts", type=int, default=24)
    ap.add_argument("--measure-rollouts", type=int, default=1)
    ap.add_argument("--measure-heading-seed", type=int, default=9000)
    ap.add_argument("--mixed-rollouts", type=int, default=1)
    ap.add_argument("--collect-start-set", default="train", choices=["train", "extra"],
                    help="start points of the mixed collection flights: the 24 training starts, or the "
                         "world's extra training-region starts (more start geometries; the measurement "
                         "flights stay on the training starts)")
    ap.add_argument("--collect-starts", type=int, default=None,
                    help="mixed collection from starts 0..N of --collect-start-set (default: --starts)")
    ap.add_argument("--beta0", type=float, default=0.5, help="round r mixes with beta = beta0 ** r")
    ap.add_argument("--takeover-clearance-m", type=float, default=1.0)
    ap.add_argument("--search-rule", default="human", choices=["human", "turn-memory", "turn-memory-detour"],
                    help="the shadow expert's search labels: the demonstrations' human search, or a steady "
                         "turn the way the pilot last turned (its turn-memory context)")
    ap.add_argument("--weight", type=int, default=3, help="repetition of each on-policy set in training")
    ap.add_argument("--first-budget", type=int, default=116000, help="round 1 sample budget (from scratch)")
    ap.add_argument("--budget", type=int, default=40000, help="fine-tuning sample budget, rounds >= 2")
    ap.add_argument("--round1-budget", type=int, default=None,
                    help="round 1 sample budget when it fine-tunes --round0-init (default: --budget); more "
                         "steps for a first fine-tune that also adapts the weights to another input size")
    ap.add_argument("--finetune-lr", type=float, default=1.5e-4, help="learning rate when fine-tuning")
    ap.add_argument("--world-seed", type=int, default=7)
    ap.add_argument("--max-time-s", type=float, default=60.0, help="episode time limit of every flight, s")
    ap.add_argument("--camera-px", type=int, default=112,
                    help="side of the simulated camera's frames every flight is flown and collected from, px "
                         "(112: gril-pilot's SITL default, which flies the shipped GRIL as 224 does at about "
                         "2x the rate, reports/2026-12-22-camera-px; 224: the demonstrations' camera and "
                         "that of every loop before 2026-12-25)")
    ap.add_argument("--jobs", type=int, default=(os.cpu_count() or 1) + 1,
                    help="rollouts flown at once (default: one more than the cores, as gril-pilot eval)")
    ap.add_argument("--pilot", default=str(ROOT / "target/release/gril-pilot"))
    ap.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                    help="extra training config overrides (every round)")
    ap.add_argument("--blend-previous", type=float, default=1.0, metavar="A",
                    help="a round's model is A x the fine-tuned weights + (1 - A) x the previous round's "
                         "(gril_train blend; 1 = the fine-tune itself; needs a previous checkpoint)")
    ap.add_argument("--shadow-set", action="append", default=[], metavar="KEY=VALUE",
                    help="a shadow-expert setting for every collection flight (gril-pilot eval --shadow-set, "
                         "e.g. expert.cruise_speed_mps=3.5: a more conservative labeller); repeatable")
    ap.add_argument("--extra-data", action="append", default=[], metavar="DIR[@K]",
                    help="on-policy data from an earlier loop, added to every round's training set "
                         "(default weight: --weight)")
    args = ap.parse_args(argv)
    if not 0.0 < args.blend_previous <= 1.0:
        ap.error("--blend-previous must be in (0, 1]")
    out = Path(args.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    csv_path = out / "dagger.csv"
    (out / "loop.json").write_text(json.dumps(vars(args), indent=2) + "\n")
    py = sys.executable
    m = args.method
    prev_model = Path(args.round0_model or ROOT / "models" / f"{m}_int8.onnx").resolve()
    prev_init = args.round0_init
    onpolicy: list[Path] = []
    from tqdm import tqdm
    bar = tqdm(total=args.rounds, desc=f"dagger {m}", unit="round")
    for r in range(1, args.rounds + 2):
        rd = out / f"round{r}"
        log = rd / "log.txt"
        sha = sha256_file(prev_model)
        row = {"round": r - 1, "model": str(prev_model.relative_to(ROOT) if prev_model.is_relative_to(ROOT)
                                             else prev_model), "model_sha256": sha}
        # 1. Measure (and collect, pure policy) the round r-1 model on the training starts.
        measure_data = rd / "onpolicy"
        t_measure = 0.0
        if not (measure_data / "manifest.json").is_file():
            t_measure = fly(args, prev_model, sha, rd / "measure", measure_data, args.measure_rollouts,
                            args.measure_heading_seed, 0.0, 0.0, f"round {r}: measure round {r - 1}", log)
        rates = outcome_rates(rd / "measure" / "results.csv")
        frames, _ = manifest_frames(measure_data)
        row.update(train_rollouts=rates["rollouts"], train_reached_pct=f"{rates['reached']:.1f}",
                   train_collision_pct=f"{rates['collision']:.1f}", train_timeout_pct=f"{rates['timeout']:.1f}")
        if t_measure:
            row["measure_s"] = f"{t_measure:.0f}"
        tqdm.write(f"round {r - 1} model: {rates['reached']:.1f} % reached, {rates['collision']:.1f} % collisions "
                   f"on {rates['rollouts']} training-start rollouts")
        if r > args.rounds:
            row.update(onpolicy_frames=0, onpolicy_frames_total=sum(manifest_frames(p)[0] for p in onpolicy))
            write_row(csv_path, row)
            break
        onpolicy.append(measure_data)
        # 2. Mixed collection.
        beta = args.beta0 ** r
        t_collect = 0.0
        expert_frames = 0
        mixed = rd / "mixed"
        if args.mixed_rollouts > 0 and not (mixed / "manifest.json").is_file():
            t_collect = fly(args, prev_model, sha, rd / "mixed_report", mixed, args.mixed_rollouts, 100 + r,
                            beta, args.takeover_clearance_m,
                            f"round {r}: mixed, beta {beta}, {args.collect_start_set} starts", log,
                            start_set=args.collect_start_set, starts=args.collect_starts)
        if (mixed / "manifest.json").is_file():  # also one collected before a resume without mixing
            f2, expert_frames = manifest_frames(mixed)
            frames += f2
            onpolicy.append(mixed)
        # 3. Train.
        model_json = rd / f"{m}.json"
        t_train = 0.0
        budget = args.budget
        if r == 1:
            budget = args.first_budget if prev_init is None else (args.round1_budget or args.budget)
        if not model_json.is_file():
            cmd = [py, "-m", "gril_train", "build", "--method", m, "--out", str(rd), "--runs", str(rd / "runs"),
                   "--run-name", f"{m}_round{r}", "--data", str(Path(args.demos).resolve())]
            for p in onpolicy:
                cmd += ["--data", f"{p}@{args.weight}"]
            for x in args.extra_data:
                cmd += ["--data", x if "@" in Path(x).name else f"{Path(x).resolve()}@{args.weight}"]
            if prev_init:
                cmd += ["--init", str(prev_init)]
            # One epoch, capped at `budget` samples (a random subset of the aggregate).
            cmd += ["--set", "train.epochs=1", "--set", "train.sample_budget=0",
                    "--set", f"train.max_train_samples={budget}"]
            if prev_init:
                cmd += ["--set", f"train.lr={args.finetune_lr}"]
            for s in args.set:
                cmd += ["--set", s]
            t_train = run(cmd, log)
        rec = json.loads(model_json.read_text())
        prev_model = rd / f"{m}_int8.onnx"
        if args.blend_previous < 1.0 and prev_init:
            bd = rd / "blend"
            if not (bd / f"{m}.json").is_file():
                a = args.blend_previous
                cmd = [py, "-m", "gril_train", "blend", "--method", m, "--member", f"{prev_init}@{1.0 - a!r}",
                       "--member", f"{rec['checkpoint']}@{a!r}", "--out", str(bd), "--runs", str(bd / "runs"),
                       "--run-name", f"{m}_round{r}_blend", "--data", str(Path(args.demos).resolve())]
                for p in onpolicy:
                    cmd += ["--data", f"{p}@{args.weight}"]
                for x in args.extra_data:
                    cmd += ["--data", x if "@" in Path(x).name else f"{Path(x).resolve()}@{args.weight}"]
                for s in args.set:
                    cmd += ["--set", s]
                t_train += run(cmd, log)
            rec = json.loads((bd / f"{m}.json").read_text())
            prev_model = bd / f"{m}_int8.onnx"
        prev_init = str(rec["checkpoint"])
        mixed_done = (mixed / "manifest.json").is_file()
        # The mixing as it was flown (a resumed loop may run with other options than the round's).
        flown = json.loads((mixed / "manifest.json").read_text()).get("collection", {}) if mixed_done else {}
        row.update(onpolicy_frames=frames, onpolicy_frames_total=sum(manifest_frames(p)[0] for p in onpolicy),
                   expert_frames=expert_frames, weight=args.weight, sample_budget=budget,
                   beta=flown.get("beta", beta) if mixed_done else "",
                   takeover_clearance_m=flown.get("takeover_clearance_m", args.takeover_clearance_m) if mixed_done else "")
        if t_collect:
            row["collect_s"] = f"{t_collect:.0f}"
        if t_train:
            row["train_s"] = f"{t_train:.0f}"
        write_row(csv_path, row)
        plot(csv_path, out / "dagger.png", m)
        bar.update(1)
    bar.close()
    plot(csv_path, out / "dagger.png", m)
    print(f"dagger: {csv_path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
