"""Campaigns on Ray: one ``gril-pilot eval`` plan (an evaluation, or an on-policy collection) fanned
out over the workers of a Ray cluster, one rollout per task, gathered into the same report folder.

    python -m gril_train campaign --out DIR [--collect DIR] [--workers N | --address ADDR]
                                  [--ship runtime-env|shared] [--retries R] -- EVAL OPTIONS...

``EVAL OPTIONS`` are those of ``gril-pilot eval`` (``--models``, ``--task``, ``--starts``,
``--start-set``, ``--rollouts``, ``--heading-seed``, ``--seed``, ``--wind-max-mps``,
``--max-time-s``, the collection's ``--beta`` ...), without ``--out``, ``--collect`` and ``--jobs``,
which the campaign sets. How it runs:

1. ``gril-pilot eval OPTIONS --list-rollouts`` gives the plan (checking the options and models
   before anything flies) and its key (the hash of everything that decides a flight).
2. Each rollout is a Ray task (one CPU): on its worker it runs ``gril-pilot eval OPTIONS --jobs 1
   --rollout-index I`` into a scratch folder (one lockstep SITL flight on that worker's loopback,
   the real binary, MJPEG over HTTP and MAVLink over TCP as always) and returns the rollout's
   record, its flight log and its collected frames. The driver writes them into ``--out`` (and
   ``--collect``), the record last, so a record on disk means a whole rollout.
3. ``gril-pilot eval OPTIONS --assemble`` writes ``results.csv``, ``table.md``, the figures (and the
   collection's ``manifest.json``) with the same code as a local run.

Ray runs its workers at niceness 15; each flight is set back to the niceness of the process that
started the campaign where the OS allows it (root, or RLIMIT_NICE), so that beside other work it
gets the CPU a local ``gril-pilot eval`` would; ``campaign.json`` records what each node ran at.

Resumable: a rollout whose record is in ``DIR/rollouts/`` with this plan's key is not flown again.
A task that fails (the binary exits non-zero, or the worker dies: its flight is killed with it) is
counted, logged and submitted again, up to ``--retries`` times; a rollout still failing is named and
the campaign stops before assembling (exit status 1), never silently short.

Where workers find the binary and the models (``--ship``):
- ``runtime-env`` (default): a staging folder with a stripped copy of ``target/release/gril-pilot``,
  every file named by a relative path in the options (models, their ``MODELS.md``, the config) at
  the same relative path, becomes the job's Ray ``runtime_env`` ``working_dir``; Ray uploads it to
  the cluster and every worker runs in its own copy. Nodes need only the same CPU architecture and a
  compatible glibc, nothing of this repository. Paths in the options must be relative to the
  repository root, so ``results.csv`` names the models as a local run does.
- ``shared``: the repository (binary, models) is at the same path on every node (a shared file
  system or identical images); workers run there.

Ray is the optional ``campaign`` extra of this package (``pip install -e 'training[campaign]'``);
``ray.init()`` starts a local instance with ``--workers`` CPUs (default: one more than the cores, as
``gril-pilot eval --jobs``) unless ``--address`` joins a cluster.
``campaign.json`` in the report folder records the plan, the failures and the throughput.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
DEFAULT_BIN = ROOT / "target" / "release" / "gril-pilot"
RECORDS = "rollouts"
# Options the campaign sets itself.
RESERVED = ("--out", "--collect", "--jobs", "--rollout-index", "--assemble", "--list-rollouts")


class CampaignError(RuntimeError):
    """A campaign that cannot start or cannot finish (the message says why)."""


def check_eval_args(eval_args: list[str]) -> None:
    for a in eval_args:
        name = a.split("=", 1)[0]
        if name in RESERVED:
            raise CampaignError(f"{name} is set by the campaign (use the campaign's own --out/--collect/--workers)")


def plan(binary: Path, eval_args: list[str], out: Path, collect: Path | None, cwd: Path) -> list[dict]:
    """The plan of ``eval_args`` as ``gril-pilot eval --list-rollouts`` gives it."""
    cmd = [str(binary), "eval", *eval_args, "--out", str(out), "--list-rollouts"]
    if collect is not None:
        cmd += ["--collect", str(collect)]
    p = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True)
    if p.returncode != 0:
        raise CampaignError(f"gril-pilot eval refused the options: {p.stderr.strip()[-2000:]}")
    rows = [json.loads(line) for line in p.stdout.splitlines() if line.strip()]
    if not rows:
        raise CampaignError("the plan is empty")
    return rows


def record_done(out: Path, row: dict) -> bool:
    """The rollout's record is in ``out`` and belongs to this plan (same key and index)."""
    p = out / RECORDS / f"{row['stem']}.json"
    if not p.is_file():
        return False
    try:
        rec = json.loads(p.read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return rec.get("key") == row["key"] and rec.get("index") == row["index"]


def _path_tokens(eval_args: list[str]) -> list[str]:
    """Every option value (and comma-separated part) that could be a file path."""
    toks = []
    for a in eval_args:
        v = a.split("=", 1)[1] if a.startswith("--") and "=" in a else a
        if v.startswith("--"):
            continue
        toks.extend(t for t in v.split(",") if t)
    return toks


def stage(binary: Path, eval_args: list[str], root: Path, dest: Path) -> list[str]:
    """Fills ``dest`` (the runtime_env working_dir): ``bin/gril-pilot`` (stripped when ``strip`` is
    there), and every file that a relative path in ``eval_args`` names (plus the ``MODELS.md`` of
    each such file's folder), at the same relative path. Returns the files staged."""
    (dest / "bin").mkdir(parents=True, exist_ok=True)
    exe = dest / "bin" / "gril-pilot"
    if shutil.which("strip") and subprocess.run(["strip", "-o", str(exe), str(binary)]).returncode == 0:
        pass
    else:
        shutil.copy2(binary, exe)
    staged = ["bin/gril-pilot"]
    config_given = any(a == "--config" or a.startswith("--config=") for a in eval_args)
    toks = _path_tokens(eval_args) + ([] if config_given else ["config/sitl.toml"])
    for t in toks:
        p = Path(t)
        if p.is_absolute():
            if p.exists():
                raise CampaignError(f"{t}: an absolute path cannot be shipped in the runtime env; "
                                    "give it relative to the repository root, or use --ship shared")
            continue
        src = root / p
        if not src.is_file():
            continue
        for f in {p, p.parent / "MODELS.md"}:
            if (root / f).is_file() and not (dest / f).exists():
                (dest / f).parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(root / f, dest / f)
                staged.append(str(f))
    return staged


def _child_setup(nice: int | None) -> None:
    """In the child: SIGKILL when the Ray worker that started it dies (Linux prctl), so a killed
    worker leaves no flight behind; and the niceness of the process that started the campaign
    where the OS allows it (Ray runs its workers at niceness 15, so beside any other work a
    flight would get a fraction of the CPU a local `gril-pilot eval` gets)."""
    try:
        import ctypes
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
    except OSError:
        pass
    if nice is not None:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, nice)
        except OSError:
            pass  # not allowed (RLIMIT_NICE): the flight runs at the worker's niceness


def fly_one(index: int, attempt: int, eval_args: list[str], collect: bool, workdir: str | None,
            binary: str | None, nice: int | None, kill_worker_after_s: float | None) -> dict:
    """One rollout on this worker: the real binary into a scratch folder; returns its files.
    ``workdir``/``binary`` None: the runtime env's working_dir (the current folder) and its
    ``bin/gril-pilot``; else the shared repository and binary. ``kill_worker_after_s`` (fault
    injection for the tests): the worker kills itself this long after the flight started."""
    cwd = Path(workdir) if workdir else Path.cwd()
    exe = Path(binary) if binary else cwd / "bin" / "gril-pilot"
    if not exe.is_file():
        raise CampaignError(f"{socket.gethostname()}: no gril-pilot at {exe} (see --ship)")
    tmp = Path(tempfile.mkdtemp(prefix=f"gril-rollout{index}-"))
    try:
        out, col = tmp / "out", tmp / "collect"
        cmd = [str(exe), "eval", *eval_args, "--out", str(out), "--jobs", "1", "--rollout-index", str(index)]
        if collect:
            cmd += ["--collect", str(col)]
        env = dict(os.environ)
        env.setdefault("RUST_LOG", "warn")
        t0 = time.monotonic()
        with open(tmp / "stderr.log", "wb") as err:
            child = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.DEVNULL, stderr=err, env=env,
                                     preexec_fn=lambda: _child_setup(nice))
            try:
                child_nice = os.getpriority(os.PRIO_PROCESS, child.pid)
            except OSError:
                child_nice = None
            if kill_worker_after_s is not None:
                try:
                    child.wait(timeout=kill_worker_after_s)
                except subprocess.TimeoutExpired:
                    os.kill(os.getpid(), signal.SIGKILL)
            rc = child.wait()
        wall_s = time.monotonic() - t0
        if rc != 0:
            tail = (tmp / "stderr.log").read_text(errors="replace")[-1500:]
            raise CampaignError(f"rollout #{index} attempt {attempt} on {socket.gethostname()}: "
                                f"gril-pilot exited with status {rc}: {tail}")
        files = {"out": {}, "collect": {}}
        for key, base in (("out", out), ("collect", col)):
            if base.is_dir():
                for f in sorted(base.rglob("*")):
                    if f.is_file():
                        files[key][f.relative_to(base).as_posix()] = f.read_bytes()
        return {"index": index, "attempt": attempt, "node": socket.gethostname(), "wall_s": wall_s,
                "code": __file__, "exe": str(exe), "nice": child_nice, "files": files}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _write(base: Path, rel: str, data: bytes) -> None:
    p = base / rel
    if ".." in Path(rel).parts or Path(rel).is_absolute():
        raise CampaignError(f"refusing to write {rel!r} outside {base}")
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(p.name + ".part")
    tmp.write_bytes(data)
    tmp.replace(p)


def store(result: dict, out: Path, collect: Path | None) -> None:
    """Writes a finished rollout's files; its record (``rollouts/*.json``) last."""
    files = result["files"]
    if files["collect"]:
        if collect is None:
            raise CampaignError("a worker returned collected frames but the campaign collects nothing")
        for rel, data in files["collect"].items():
            _write(collect, rel, data)
    records = [rel for rel in files["out"] if rel.startswith(RECORDS + "/") and rel.endswith(".json")]
    for rel, data in files["out"].items():
        if rel not in records:
            _write(out, rel, data)
    if len(records) != 1:
        raise CampaignError(f"rollout #{result['index']}: {len(records)} records returned, expected 1")
    _write(out, records[0], files["out"][records[0]])


def simulated_s(out: Path, stems: set[str]) -> tuple[float, int]:
    """Sum of simulated episode time and frames over the records of ``stems``."""
    sim, frames = 0.0, 0
    for s in stems:
        rec = json.loads((out / RECORDS / f"{s}.json").read_text())
        sim += float(rec["duration_s"])
        frames += int(rec["frames"])
    return sim, frames


def default_workers(cpus: int | None = None) -> int:
    """Rollouts a local Ray flies at once: one more than the cores, as ``gril-pilot eval
    --jobs`` (a lockstep flight waits on its two threads' hand-offs, so one per core leaves the
    cores idle part of the time: 3 jobs on 2 cores flew 15.5x real time against 13.1x with 2,
    reports/2026-12-22-weight-ema)."""
    return (cpus if cpus is not None else (os.cpu_count() or 1)) + 1


def run_campaign(eval_args: list[str], out: Path, *, collect: Path | None = None, workers: int | None = None,
                 address: str | None = None, ship: str = "runtime-env", retries: int = 2,
                 binary: Path = DEFAULT_BIN, root: Path = ROOT, progress: bool = True,
                 kill_first_attempt_of: set[int] | None = None, kill_after_s: float = 1.0) -> dict:
    """Runs the campaign (see the module docs) and returns what ``campaign.json`` records."""
    import ray  # the optional extra: imported only here

    check_eval_args(eval_args)
    if ship not in ("runtime-env", "shared"):
        raise CampaignError(f"--ship {ship!r}: expected runtime-env or shared")
    if retries < 0:
        raise CampaignError("--retries must be >= 0")
    binary = Path(binary)
    if not binary.is_file():
        raise CampaignError(f"no gril-pilot binary at {binary}: cargo build --release --bins")
    out = Path(out).resolve()
    collect = Path(collect).resolve() if collect is not None else None
    t_start = time.monotonic()
    rows = plan(binary, eval_args, out, collect, root)
    key = rows[0]["key"]
    out.mkdir(parents=True, exist_ok=True)
    state = out / "campaign.json"
    if state.is_file():
        prev = json.loads(state.read_text())
        if prev.get("key") != key:
            raise CampaignError(f"{out} holds a campaign of other options (key {prev.get('key')}, this one {key}): "
                                "choose another --out")
    todo = [r for r in rows if not record_done(out, r)]
    resumed = len(rows) - len(todo)

    kill = kill_first_attempt_of or set()
    init_kw: dict = {"include_dashboard": False, "log_to_driver": False}
    if address:
        init_kw["address"] = address
    else:
        init_kw["num_cpus"] = workers or default_workers()
    stage_dir = None
    # This package goes with the job (Ray uploads it), so workers need Python and ray, not
    # gril_train installed.
    runtime_env: dict = {"py_modules": [str(Path(__file__).resolve().parent)], "excludes": ["__pycache__"]}
    init_kw["runtime_env"] = runtime_env
    if ship == "runtime-env":
        stage_dir = Path(tempfile.mkdtemp(prefix="gril-campaign-stage-"))
        staged = stage(binary, eval_args, root, stage_dir)
        runtime_env["working_dir"] = str(stage_dir)
        workdir, exe = None, None
    else:
        staged = []
        workdir, exe = str(root), str(binary.resolve())
    failures: list[dict] = []
    lost: list[int] = []
    flown_stems: set[str] = set()
    workers_ran: set[tuple[str, str, str, int | None]] = set()
    my_nice = os.getpriority(os.PRIO_PROCESS, 0)
    t_ray = time.monotonic()
    ray.init(**init_kw)
    try:
        cluster_cpus = int(ray.cluster_resources().get("CPU", 0))
        task = ray.remote(num_cpus=1, max_retries=0)(fly_one)
        by_index = {r["index"]: r for r in rows}
        pending: dict = {}

        def submit(index: int, attempt: int) -> None:
            k = kill_after_s if (attempt == 0 and index in kill) else None
            ref = task.remote(index, attempt, eval_args, collect is not None, workdir, exe, my_nice, k)
            pending[ref] = (index, attempt)

        t_fly = time.monotonic()
        for r in todo:
            submit(r["index"], 0)
        bar = None
        if progress:
            from tqdm import tqdm
            bar = tqdm(total=len(rows), initial=resumed, unit="rollout", desc="campaign", file=sys.stderr)
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=1)
            ref = ready[0]
            index, attempt = pending.pop(ref)
            try:
                result = ray.get(ref)
            except Exception as e:  # ray.exceptions.RayError (worker died, task raised), or ours
                text = str(e).strip().splitlines()
                failures.append({"index": index, "stem": by_index[index]["stem"], "attempt": attempt,
                                 "error": type(e).__name__, "text": " | ".join(text[-6:])[-800:]})
                if bar is not None:
                    bar.write(f"rollout #{index} attempt {attempt} failed ({type(e).__name__}); "
                              + ("retrying" if attempt < retries else "giving up"))
                if attempt < retries:
                    submit(index, attempt + 1)
                else:
                    lost.append(index)
                continue
            store(result, out, collect)
            flown_stems.add(by_index[index]["stem"])
            workers_ran.add((result["node"], result["code"], result["exe"], result["nice"]))
            if bar is not None:
                bar.update(1)
        fly_wall_s = time.monotonic() - t_fly
        if bar is not None:
            bar.close()
    finally:
        ray.shutdown()
        if stage_dir is not None:
            shutil.rmtree(stage_dir, ignore_errors=True)

    sim_s, frames = simulated_s(out, flown_stems)
    # Cores the flights ran on: a cluster's CPUs; a local instance's workers, but no more than
    # the machine has (the default oversubscribes by one).
    cores = min(cluster_cpus or 1, max(len(todo), 1))
    if not address:
        cores = min(cores, os.cpu_count() or 1)
    summary = {
        "format": "gril-campaign/1",
        "key": key,
        "eval_args": eval_args,
        "collect": str(collect) if collect else None,
        "ray": {"address": address or "local", "cluster_cpus": cluster_cpus, "ship": ship, "staged": staged,
                "workers": [{"node": n, "code": c, "exe": e, "nice": ni} for n, c, e, ni in sorted(workers_ran, key=str)]},
        "rollouts": len(rows), "flown": len(flown_stems), "resumed": resumed,
        "failures": failures, "retries_allowed": retries, "lost": sorted(lost),
        "throughput": {
            "simulated_s": round(sim_s, 3), "frames": frames,
            "fly_wall_s": round(fly_wall_s, 3), "ray_init_s": round(t_fly - t_ray, 3),
            "wall_s": None, "cores": cores,
            "real_time_factor": round(sim_s / fly_wall_s, 3) if fly_wall_s > 0 and flown_stems else None,
            "per_core": round(sim_s / fly_wall_s / cores, 3) if fly_wall_s > 0 and flown_stems else None,
        },
        "status": "incomplete" if lost else "flown",
    }
    if lost:
        summary["throughput"]["wall_s"] = round(time.monotonic() - t_start, 3)
        state.write_text(json.dumps(summary, indent=2) + "\n")
        raise CampaignError(f"{len(lost)} rollout(s) failed {retries + 1} time(s) and are not in the report: "
                            + ", ".join(f"#{i} {by_index[i]['stem']}" for i in sorted(lost))
                            + f" (see {state}); run the campaign again to retry them")
    cmd = [str(binary), "eval", *eval_args, "--out", str(out), "--assemble"]
    if collect is not None:
        cmd += ["--collect", str(collect)]
    p = subprocess.run(cmd, cwd=root, capture_output=True, text=True)
    if p.returncode != 0:
        summary["status"] = "assembly failed"
        state.write_text(json.dumps(summary, indent=2) + "\n")
        raise CampaignError(f"assembly failed: {p.stderr.strip()[-2000:]}")
    summary["status"] = "assembled"
    summary["throughput"]["wall_s"] = round(time.monotonic() - t_start, 3)
    state.write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def results_rows(path: Path) -> list[dict]:
    """``results.csv`` as dicts."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if "--" in argv:
        i = argv.index("--")
        own, eval_args = argv[:i], argv[i + 1:]
    else:
        own, eval_args = argv, []
    ap = argparse.ArgumentParser(prog="gril_train campaign", description=__doc__.split("\n\n")[0],
                                 epilog="EVAL OPTIONS follow `--`: those of `gril-pilot eval`.")
    ap.add_argument("--out", required=True, help="report folder (resumed when it holds this campaign)")
    ap.add_argument("--collect", default=None, help="on-policy collection: the dataset folder (as eval --collect)")
    ap.add_argument("--workers", type=int, default=None,
                    help="local Ray: rollouts flown at once (default: one more than the cores)")
    ap.add_argument("--address", default=None, help="join this Ray cluster (e.g. ray://head:10001 or auto)")
    ap.add_argument("--ship", default="runtime-env", choices=["runtime-env", "shared"],
                    help="how workers get the binary and models (see the module docs)")
    ap.add_argument("--retries", type=int, default=2, help="times a failed rollout is submitted again")
    ap.add_argument("--bin", default=str(DEFAULT_BIN), help="the gril-pilot binary")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(own)
    if not eval_args:
        ap.error("no eval options after `--` (at least --models or --expert)")
    try:
        s = run_campaign(eval_args, Path(a.out), collect=Path(a.collect) if a.collect else None,
                         workers=a.workers, address=a.address, ship=a.ship, retries=a.retries,
                         binary=Path(a.bin), progress=not a.no_progress)
    except CampaignError as e:
        print(f"campaign: {e}", file=sys.stderr)
        return 1
    t = s["throughput"]
    print((Path(a.out) / "table.md").read_text(), end="")
    rtf = "-" if t["real_time_factor"] is None else f"{t['real_time_factor']:.2f}x real time, {t['per_core']:.2f}x per core"
    print(f"campaign: {s['rollouts']} rollouts ({s['flown']} flown, {s['resumed']} resumed, "
          f"{len(s['failures'])} failed attempts retried); {t['simulated_s']:.1f} s simulated in "
          f"{t['fly_wall_s']:.1f} s of flying on {s['ray']['cluster_cpus']} Ray CPU(s): {rtf}; "
          f"{t['wall_s']:.1f} s wall in all (Ray start {t['ray_init_s']:.1f} s, assembly included)")
    print(f"report: {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
