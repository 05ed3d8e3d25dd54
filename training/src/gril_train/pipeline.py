"""Train, export, quantize and document every shipped model (``regenerate``)."""

from __future__ import annotations

import hashlib
import json
import logging
import shutil
import time
from pathlib import Path

import numpy as np

from .augment import gather_images
from .config import METHODS, TRAINING_DIR, Config
from .export import check_contract, compare_torch_onnx, export_onnx
from .losses import REFERENCE_WIDTH_PX
from .models import has_gaze_output
from .quantize import compare_int8_float, count_quantized, quantize_model
from .train import Prepared, load_init_checkpoint, load_run_model, prepare_data, train

log = logging.getLogger(__name__)


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def calibration_frames(p: Prepared, n: int, seed: int) -> np.ndarray:
    """``n`` real training frames (seeded draw, flipped copies included), uint8 [n, H, W, 3]."""
    n = min(n, len(p.train))
    idx = np.sort(np.random.default_rng(seed).choice(len(p.train), n, replace=False))
    return gather_images(p.frames, p.train, idx)


def validation_frames(p: Prepared, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Images, actions, gaze, gaze mask and turn-memory context ([k, 1]) of (up to ``n``, 0 = all)
    validation samples; falls back to training samples when there is no validation split."""
    s = p.val if len(p.val) else p.train
    idx = np.arange(len(s))
    if n and len(s) > n:
        idx = np.sort(np.random.default_rng(0).choice(len(s), n, replace=False))
    return gather_images(p.frames, s, idx), s.action[idx], s.gaze[idx], s.gaze_valid[idx], s.context[idx]


def _gaze_err_px(pred: np.ndarray, gaze: np.ndarray, valid: np.ndarray) -> float | None:
    if not valid.any():
        return None
    return float(np.linalg.norm((pred[valid] - gaze[valid]) * REFERENCE_WIDTH_PX, axis=1).mean())


def build_method(method: str, p: Prepared, cfg: Config, runs_dir: Path, models_dir: Path,
                 run_name: str | None = None, init: str | Path | None = None,
                 ship_fp32: bool | None = None, trained_run_dir: Path | None = None) -> dict:
    """Train (or, with ``init``, fine-tune) one method, export float ONNX, quantize to int8 into
    ``models_dir``; returns its record.

    ``ship_fp32``: also copy the float file to ``models_dir/<method>_fp32.onnx`` (default: GRIL
    only, as shipped in models/). ``trained_run_dir``: a run directory made otherwise (``blend``)
    to export and quantize instead of training one."""
    t0 = time.perf_counter()
    models_dir = Path(models_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    if ship_fp32 is None:
        ship_fp32 = method == "gril"
    run_dir = trained_run_dir or train(method, p, cfg, runs_dir, run_name=run_name, init=init)
    _, model, mcfg, record = load_run_model(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    fp32 = run_dir / f"{method}_fp32.onnx"
    export_onnx(model, method, mcfg, p.ds.dataset_id, p.ds.sha256, fp32)
    images, actions, gaze, gvalid, contexts = validation_frames(p, cfg.quant.compare_frames)
    export_diff = compare_torch_onnx(model, method, fp32, images[: min(64, len(images))])
    int8 = models_dir / f"{method}_int8.onnx"
    calib = calibration_frames(p, cfg.quant.calibration_frames, cfg.quant.calibration_seed)
    quantize_model(fp32, int8, calib, cfg.quant)
    check_contract(fp32, method, "none")
    check_contract(int8, method, "int8")
    qcmp = compare_int8_float(fp32, int8, images, actions, contexts)
    if has_gaze_output(method):
        from .export import ort_outputs
        fo, qo = ort_outputs(fp32, images), ort_outputs(int8, images)
        qcmp["float_gaze_err_px224"] = _gaze_err_px(fo["gaze"], gaze, gvalid)
        qcmp["int8_gaze_err_px224"] = _gaze_err_px(qo["gaze"], gaze, gvalid)
    files = {int8.name: sha256_file(int8)}
    if ship_fp32:
        shipped_fp32 = models_dir / f"{method}_fp32.onnx"
        shutil.copyfile(fp32, shipped_fp32)
        files[shipped_fp32.name] = sha256_file(shipped_fp32)
    ops = count_quantized(int8)
    rec = {
        "method": method, "run_dir": str(run_dir), "checkpoint": str(run_dir / "best.pt"), "files": files,
        "dataset": {"id": p.ds.dataset_id, "sha256": p.ds.sha256, "roots": p.roots},
        "init": record.get("init"),
        "input": f"rgb8_nhwc_{mcfg.data.height_px}x{mcfg.data.width_px}",
        "epochs": summary["epochs"], "best_epoch": summary["best"].get("epoch"),
        "train_samples": summary["train_samples"], "val_samples": len(p.val),
        "train_time_s": summary["train_time_s"], "val": summary["val"],
        "export_max_abs_diff": export_diff, "int8_vs_float": qcmp,
        "int8_ops": {k: ops.get(k, 0) for k in ("QuantizeLinear", "DequantizeLinear", "Conv", "Gemm")},
        "total_time_s": round(time.perf_counter() - t0, 1),
        "config": record["config"],
    }
    if method == "agil":
        rec["gaze_stage"] = summary.get("gaze_stage")
    (run_dir / "model_record.json").write_text(json.dumps(rec, indent=2))
    return rec


def _f(v, fmt="{:.5f}") -> str:
    return "-" if v is None else fmt.format(v)


def write_models_md(records: list[dict], path: Path, cfg: Config) -> None:
    lines = ["# Shipped models", "",
             "Generated by gril_train.pipeline (`training/regenerate_models.sh`; `gril_train ship` for a "
             "model made elsewhere, e.g. by on-policy training); do not edit by hand.", "",
             "Contract: docs/architecture.md \"Model (ONNX)\": input `image` uint8 NHWC [1,H,W,3] RGB "
             "(normalization inside the graph), output `action` [1,4] roll, pitch, yaw_rate, throttle "
             "in [-1,1], and `gaze` [1,2] (x, y in [0,1]) for GRIL and AGIL; a model trained with a context "
             "also takes `context` float32 [1, C], declared in `gril.context`, which the pilot feeds. The "
             "pilot resizes camera frames to the model's H, W.", "",
             "## Files", "", "| file | method | sha256 |", "|---|---|---|"]
    for r in records:
        for name, sha in r["files"].items():
            lines.append(f"| `{name}` | {r['method']} | `{sha}` |")
    lines += ["", "## Validation (episodes held out of training, unaugmented frames)", "",
              "| method | input | epochs (best) | train samples | val samples | MSE roll | MSE pitch | MSE yaw_rate "
              "| MSE throttle | weighted MSE | gaze err px@224 | training time |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in records:
        v = r["val"]
        lines.append(
            f"| {r['method']} | {r['input']} | {r['epochs']} ({r['best_epoch']}) | {r['train_samples']} | "
            f"{r['val_samples']} | {_f(v.get('mse_roll'))} | {_f(v.get('mse_pitch'))} | {_f(v.get('mse_yaw'))} | "
            f"{_f(v.get('mse_throttle'))} | {_f(v.get('mse_weighted'))} | "
            f"{_f(v.get('gaze_err_px224'), '{:.1f}')} | {r['train_time_s'] / 60:.1f} min |")
    lines += ["", "## Export and int8 quantization", "",
              "Float export vs PyTorch: max abs difference over up to 64 validation frames (onnxruntime). "
              "int8 vs float: onnxruntime outputs of both files on the validation frames.", "",
              "| method | export max abs diff (action / gaze) | int8-float action max / mean abs | "
              "int8-float gaze max / mean abs | action MSE float / int8 | gaze err px float / int8 | "
              "Q/DQ nodes |", "|---|---|---|---|---|---|---|"]
    for r in records:
        e, q = r["export_max_abs_diff"], r["int8_vs_float"]
        lines.append(
            f"| {r['method']} | {_f(e.get('max_abs_diff_action'), '{:.2e}')} / "
            f"{_f(e.get('max_abs_diff_gaze'), '{:.2e}')} | {_f(q.get('action_max_abs_diff'), '{:.4f}')} / "
            f"{_f(q.get('action_mean_abs_diff'), '{:.4f}')} | {_f(q.get('gaze_max_abs_diff'), '{:.4f}')} / "
            f"{_f(q.get('gaze_mean_abs_diff'), '{:.4f}')} | {_f(q.get('float_action_mse'))} / "
            f"{_f(q.get('int8_action_mse'))} | {_f(q.get('float_gaze_err_px224'), '{:.1f}')} / "
            f"{_f(q.get('int8_gaze_err_px224'), '{:.1f}')} | {r['int8_ops']['QuantizeLinear']} / "
            f"{r['int8_ops']['DequantizeLinear']} |")
    lines += ["", "## How each model was made", "",
              "| method | command that regenerates it | fine-tuned from | dataset | config beyond the one below |",
              "|---|---|---|---|---|"]
    base = cfg.to_dict()
    for r in records:
        init = r.get("init") or {}
        diff = _config_diff(base, r.get("config") or {})
        lines.append(f"| {r['method']} | `{r.get('made_by') or 'training/regenerate_models.sh DATASET --methods ' + r['method']}` "
                     f"| {('`' + Path(init['path']).name + '` sha256 `' + init['sha256'][:12] + '...`') if init else 'scratch'} "
                     f"| `{str(r['dataset'].get('id'))[:40]}{'...' if len(str(r['dataset'].get('id'))) > 40 else ''}` "
                     f"| {', '.join(f'`{k}={v}`' for k, v in diff) or '-'} |")
    ds = records[0]["dataset"] if records else {}
    lines += ["", "## Data and training", "",
              f"Dataset `{ds.get('id')}`, sha256 `{ds.get('sha256')}`. Split by episode "
              f"(val fraction {cfg.data.val_fraction}, seed {cfg.data.split_seed}); appendix B on the training "
              "split: a horizontally flipped copy of each trajectory, then 90% of zero-yaw samples rejected.", ""]
    roots = ds.get("roots") or []
    if len(roots) > 1 or any(r.get("weight", 1) != 1 for r in roots):
        lines += ["Aggregated from these roots (each split and augmented on its own; training samples "
                  "repeated `weight` times); the sha256 above is that of their sorted `id:sha256:weight` lines:", "",
                  "| root id | sha256 | weight | train / val episodes | train / val samples |",
                  "|---|---|---|---|---|"]
        lines += [f"| `{r['id']}` | `{r['sha256']}` | {r['weight']} | {r['train_episodes']} / {r['val_episodes']} | "
                  f"{r['train_samples']} / {r['val_samples']} |" for r in roots]
        lines.append("")
    lines += [
              "Training config (each file's own is in its `gril.train_config`; the differences are in the table "
              "above):", "",
              "```json", json.dumps(cfg.to_dict(), indent=2), "```", ""]
    path.write_text("\n".join(lines))


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _config_diff(base: dict, other: dict) -> list[tuple[str, object]]:
    """(key, value) of ``other``'s settings that differ from ``base`` (progress/threads ignored)."""
    fb, fo = _flat(base), _flat(other)
    skip = {"train.progress", "train.threads"}
    return [(k, fo[k]) for k in sorted(fo) if k not in skip and fb.get(k) != fo[k]]


SHIPPED_MODELS_DIR = TRAINING_DIR.parent / "models"


def ship(record_path: str | Path, made_by: str, cfg: Config, models_dir: str | Path | None = None,
         ship_fp32: bool | None = None) -> dict:
    """Makes a `build` output (an on-policy round) the shipped model of its method: copies its
    ``<method>_int8.onnx`` (and ``_fp32``) into models/, checking each file's sha256 against the
    record, replaces the method's entry in models.json with the record plus ``made_by`` (the
    command that regenerates it), and rewrites MODELS.md. The other methods' entries stay.

    ``ship_fp32``: also ship the float file (default: GRIL only, as ``regenerate`` does: Table 1's
    int8-against-float row is GRIL's; a baseline's float file stays in its build folder)."""
    record_path = Path(record_path)
    rec = json.loads(record_path.read_text())
    method = rec.get("method")
    if method not in METHODS:
        raise ValueError(f"{record_path}: not a gril_train build record (method {method!r})")
    if not made_by.strip():
        raise ValueError("ship needs --made-by: the command that regenerates the model")
    if ship_fp32 is None:
        ship_fp32 = method == "gril"
    files = {n: h for n, h in rec["files"].items() if ship_fp32 or not n.endswith("_fp32.onnx")}
    if not any(n.endswith("_int8.onnx") for n in files):
        raise ValueError(f"{record_path}: lists no int8 model to ship")
    rec = {**rec, "files": files}
    models_dir = Path(models_dir) if models_dir is not None else SHIPPED_MODELS_DIR
    src_dir = record_path.parent
    for name, sha in rec["files"].items():
        src = src_dir / name
        if not src.is_file():
            raise ValueError(f"{src}: listed in {record_path} but missing")
        if sha256_file(src) != sha:
            raise ValueError(f"{src}: sha256 differs from {record_path}; refusing to ship it")
    models_dir.mkdir(parents=True, exist_ok=True)
    for name, sha in rec["files"].items():
        shutil.copyfile(src_dir / name, models_dir / name)
        if sha256_file(models_dir / name) != sha:
            raise RuntimeError(f"copy of {name} into {models_dir} does not match its sha256")
    rec = {**rec, "made_by": made_by.strip(), "shipped_from": str(record_path)}
    merged = _merge_records(_kept_records(models_dir / "models.json", (method,)), [rec])
    (models_dir / "models.json").write_text(json.dumps(merged, indent=2))
    write_models_md(merged, models_dir / "MODELS.md", cfg)
    return rec


def refuse_shipped_out(out_dir: Path, verb: str, hint: str) -> None:
    """Raises ValueError when ``out_dir`` is the shipped models folder or inside it (only
    ``regenerate`` and ``ship`` write there)."""
    shipped = SHIPPED_MODELS_DIR.resolve()
    target = Path(out_dir).resolve()
    if target == shipped or shipped in target.parents:
        raise ValueError(f"{verb} writes outside the shipped models folder ({shipped}); {hint}")


def build(method: str, data, cfg: Config, out_dir: str | Path, runs_dir: str | Path,
          run_name: str | None = None, init: str | Path | None = None) -> dict:
    """One method, outside models/ (DAgger rounds): train or fine-tune (``init``), export and
    quantize into ``out_dir``: ``<method>_fp32.onnx``, ``<method>_int8.onnx`` and ``<method>.json``
    (the record; its ``checkpoint`` is the ``best.pt`` to pass as the next round's ``init``)."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; expected one of {', '.join(METHODS)}")
    out_dir = Path(out_dir)
    refuse_shipped_out(out_dir, "build", "use `regenerate` to replace shipped models, or give another --out")
    cfg.validate()
    if init is not None:
        load_init_checkpoint(init, method, cfg)  # refuse a mismatched checkpoint before any work
    out_dir.mkdir(parents=True, exist_ok=True)
    p = prepare_data(data, cfg)
    rec = build_method(method, p, cfg, Path(runs_dir), out_dir,
                       run_name=run_name or f"{method}_{time.strftime('%Y%m%d_%H%M%S')}", init=init, ship_fp32=True)
    (out_dir / f"{method}.json").write_text(json.dumps(rec, indent=2))
    return rec


def regenerate(data_dir: str | Path, cfg: Config, models_dir: str | Path, runs_dir: str | Path,
               methods: tuple[str, ...] = METHODS) -> list[dict]:
    models_dir, runs_dir = Path(models_dir), Path(runs_dir)
    models_dir.mkdir(parents=True, exist_ok=True)
    p = prepare_data(data_dir, cfg)
    stamp = time.strftime("%Y%m%d_%H%M%S")
    kept = _kept_records(models_dir / "models.json", methods)
    records = []
    for m in methods:
        records.append(build_method(m, p, cfg, runs_dir, models_dir, run_name=f"{m}_{stamp}"))
        merged = _merge_records(kept, records)
        (models_dir / "models.json").write_text(json.dumps(merged, indent=2))
    merged = _merge_records(kept, records)
    ids = {r["dataset"].get("id") for r in merged}
    if len(ids) > 1:
        log.warning("models/ now holds models trained on different datasets (%s): regenerate every "
                    "method from one dataset before shipping", ", ".join(sorted(str(i) for i in ids)))
    write_models_md(merged, models_dir / "MODELS.md", cfg)
    return records


def _kept_records(path: Path, retrained: tuple[str, ...]) -> list[dict]:
    """The records in an existing models.json of methods not being retrained (so regenerating one
    method keeps the others' entries in models.json and MODELS.md)."""
    if not path.exists():
        return []
    try:
        old = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        log.warning("ignoring unreadable %s: %s", path, e)
        return []
    return [r for r in old if isinstance(r, dict) and r.get("method") not in retrained]


def _merge_records(kept: list[dict], new: list[dict]) -> list[dict]:
    """kept + new, in the canonical method order."""
    order = {m: i for i, m in enumerate(METHODS)}
    return sorted(kept + new, key=lambda r: order.get(r.get("method"), len(order)))
