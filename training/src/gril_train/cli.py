"""Command line: ``python -m gril_train <command>`` (also installed as ``gril-train``).

    train      --method gril|bc|agil|cgl --data DIR [--config FILE] [--set section.key=value ...]
    export     --run RUN_DIR --out FILE.onnx
    quantize   --run RUN_DIR --data DIR --float FILE.onnx --out FILE_int8.onnx
    regenerate --data DIR [--models DIR] [--methods gril,bc,agil,cgl]
    check      FILE.onnx --method M
    diagnose   --data DIR --models A.onnx,B.onnx --out FILE.md   (offline per-phase diagnosis)
"""

from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .config import DEFAULT_CONFIG, METHODS, TRAINING_DIR, ConfigError, load_config
from .data import DatasetError


def _cfg(args):
    path = args.config if args.config else (DEFAULT_CONFIG if DEFAULT_CONFIG.is_file() else None)
    return load_config(path, args.set)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="gril_train", description="GRIL training pipeline")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p):
        p.add_argument("--config", default=None, help=f"TOML config (default {DEFAULT_CONFIG})")
        p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
        p.add_argument("-v", "--verbose", action="store_true")

    p = sub.add_parser("train")
    common(p)
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument("--data", required=True)
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p = sub.add_parser("export")
    common(p)
    p.add_argument("--run", required=True)
    p.add_argument("--out", required=True)
    p = sub.add_parser("quantize")
    common(p)
    p.add_argument("--run", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--float", dest="float_path", required=True)
    p.add_argument("--out", required=True)
    p = sub.add_parser("regenerate")
    common(p)
    p.add_argument("--data", required=True)
    p.add_argument("--models", default=str(TRAINING_DIR.parent / "models"))
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p.add_argument("--methods", default=",".join(METHODS))
    p = sub.add_parser("check")
    p.add_argument("model")
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument("-v", "--verbose", action="store_true")
    p = sub.add_parser("diagnose")
    common(p)
    p.add_argument("--data", required=True)
    p.add_argument("--models", required=True, help="comma-separated ONNX files")
    p.add_argument("--out", required=True, help="Markdown report to write")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        if args.cmd == "train":
            from .train import train
            run = train(args.method, args.data, _cfg(args), args.runs)
            print(run)
        elif args.cmd == "export":
            from .export import export_onnx
            from .train import load_run_model
            method, model, cfg, rec = load_run_model(args.run)
            out = export_onnx(model, method, cfg, rec["dataset"]["id"], rec["dataset"]["sha256"], args.out)
            print(out)
        elif args.cmd == "quantize":
            from .config import config_from_dict
            from .pipeline import calibration_frames
            from .quantize import quantize_model
            from .train import prepare_data
            rec = json.loads((Path(args.run) / "config.json").read_text())
            cfg = config_from_dict(rec["config"])
            over = _cfg(args)
            cfg.quant = over.quant
            p = prepare_data(args.data, cfg)
            q = quantize_model(args.float_path, args.out, calibration_frames(p, cfg.quant.calibration_frames,
                                                                             cfg.quant.calibration_seed), cfg.quant)
            print(q)
        elif args.cmd == "regenerate":
            from .pipeline import regenerate
            methods = tuple(m.strip() for m in args.methods.split(",") if m.strip())
            bad = [m for m in methods if m not in METHODS]
            if bad:
                raise ConfigError(f"unknown methods {bad}")
            recs = regenerate(args.data, _cfg(args), args.models, args.runs, methods)
            for r in recs:
                print(f"{r['method']}: {', '.join(r['files'])} ({r['total_time_s']:.0f} s)")
        elif args.cmd == "diagnose":
            from .diagnose import diagnose
            models = [m.strip() for m in args.models.split(",") if m.strip()]
            print(diagnose(args.data, models, _cfg(args), args.out))
        elif args.cmd == "check":
            from .export import check_contract
            meta = check_contract(args.model, args.method)
            print(json.dumps(meta, indent=2))
    except (ConfigError, DatasetError, ValueError, RuntimeError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
