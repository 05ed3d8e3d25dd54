"""Command line: ``python -m gril_train <command>`` (also installed as ``gril-train``).

    train      --method gril|bc|agil|cgl --data DIR[@K] [--data DIR2[@K] ...] [--init RUN/best.pt]
               [--run-name NAME] [--runs DIR] [--config FILE] [--set section.key=value ...]
    build      --method M --data DIR[@K] [--data ...] [--init RUN/best.pt] --out DIR [--run-name NAME]
               [--runs DIR]   (train or fine-tune, export, quantize: DIR/M_fp32.onnx, M_int8.onnx, M.json)
    blend      --method M --member BEST_PT[@W] --member ... --data DIR[@K] [--data ...] --out DIR
               [--bn-frames N] [--run-name NAME] [--runs DIR]   (weighted average of the members'
               weights, exported and quantized like `build`: model soups / WiSE-FT)
    export     --run RUN_DIR --out FILE.onnx
    quantize   --run RUN_DIR --data DIR[@K] [--data ...] --float FILE.onnx --out FILE_int8.onnx
    regenerate --data DIR[@K] [--data ...] [--models DIR] [--methods gril,bc,agil,cgl]
    check      FILE.onnx --method M
    diagnose   --data DIR --models A.onnx,B.onnx --out FILE.md   (offline per-phase diagnosis)
    dagger     --demos DIR --out LOOP_DIR [--rounds N] ...   (on-policy loop, see gril_train.dagger)
    campaign   --out DIR [--workers N | --address ADDR] -- EVAL OPTIONS   (gril-pilot eval on Ray,
               see gril_train.campaign; needs the `campaign` extra)

``--data`` may be repeated and/or comma-separated: several dataset roots (the demonstrations and
DAgger rounds), each split and augmented on its own, then aggregated. ``PATH@K`` (K >= 1 integer)
repeats that root's training samples K times. ``--init`` fine-tunes from an earlier run's
``best.pt`` (same method, model config and input size); the run's size can be set with
``--set train.max_train_samples=N`` (samples per stage, may stop part way through an epoch).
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
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["campaign"]:
        # Ray campaigns have their own options (gril_train.campaign; needs the `campaign` extra).
        from .campaign import main as campaign_main
        return campaign_main(argv[1:])
    if argv[:1] == ["dagger"]:
        # The on-policy loop has its own options (gril_train.dagger).
        from .dagger import main as dagger_main
        return dagger_main(argv[1:])
    ap = argparse.ArgumentParser(prog="gril_train", description="GRIL training pipeline")
    sub = ap.add_subparsers(dest="cmd", required=True)

    def common(p):
        p.add_argument("--config", default=None, help=f"TOML config (default {DEFAULT_CONFIG})")
        p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE")
        p.add_argument("-v", "--verbose", action="store_true")

    data_help = "dataset root, PATH or PATH@K (K: repetition weight); repeatable and/or comma-separated"

    def data_arg(p):
        p.add_argument("--data", required=True, action="append", metavar="DIR[@K]", help=data_help)

    p = sub.add_parser("train")
    common(p)
    p.add_argument("--method", required=True, choices=METHODS)
    data_arg(p)
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p.add_argument("--run-name", default=None, help="run directory name (default METHOD_<timestamp>)")
    p.add_argument("--init", default=None, metavar="BEST_PT",
                   help="fine-tune from this best.pt (or run directory) of the same method and model config")
    p = sub.add_parser("build", help="train or fine-tune one method, export and quantize it into --out")
    common(p)
    p.add_argument("--method", required=True, choices=METHODS)
    data_arg(p)
    p.add_argument("--init", default=None, metavar="BEST_PT",
                   help="fine-tune from this best.pt (or run directory) of the same method and model config")
    p.add_argument("--out", required=True, help="folder for METHOD_fp32.onnx, METHOD_int8.onnx, METHOD.json")
    p.add_argument("--run-name", default=None, help="run directory name (default METHOD_<timestamp>)")
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p = sub.add_parser("blend", help="average the weights of checkpoints of one method and model config, "
                                      "export and quantize into --out")
    common(p)
    p.add_argument("--method", required=True, choices=METHODS)
    p.add_argument("--member", required=True, action="append", metavar="BEST_PT[@W]",
                   help="a best.pt (or run directory) and its weight (default 1); repeatable")
    data_arg(p)
    p.add_argument("--out", required=True, help="folder for METHOD_fp32.onnx, METHOD_int8.onnx, METHOD.json")
    p.add_argument("--bn-frames", type=int, default=0,
                   help="recompute the BatchNorm statistics on this many training frames (0: average them)")
    p.add_argument("--run-name", default=None)
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p = sub.add_parser("export")
    common(p)
    p.add_argument("--run", required=True)
    p.add_argument("--out", required=True)
    p = sub.add_parser("quantize")
    common(p)
    p.add_argument("--run", required=True)
    data_arg(p)
    p.add_argument("--float", dest="float_path", required=True)
    p.add_argument("--out", required=True)
    p = sub.add_parser("regenerate")
    common(p)
    data_arg(p)
    p.add_argument("--models", default=str(TRAINING_DIR.parent / "models"))
    p.add_argument("--runs", default=str(TRAINING_DIR / "runs"))
    p.add_argument("--methods", default=",".join(METHODS))
    p = sub.add_parser("ship", help="make a `build` output (e.g. a DAgger round) the shipped model of its method")
    common(p)
    p.add_argument("--record", required=True, help="the METHOD.json that `build` wrote")
    p.add_argument("--made-by", required=True, help="the command that regenerates the model (for MODELS.md)")
    p.add_argument("--models", default=str(TRAINING_DIR.parent / "models"))
    p.add_argument("--fp32", action=argparse.BooleanOptionalAction, default=None,
                   help="also ship the float model (default: GRIL only, for Table 1's int8-against-float row)")
    p = sub.add_parser("import-onnx", help="a float ONNX model (e.g. a shipped *_fp32.onnx) back into a best.pt for --init")
    p.add_argument("onnx")
    data_arg(p)
    p.add_argument("--out", required=True, help="folder for best.pt")
    p.add_argument("--calib-frames", type=int, default=1024,
                   help="frames for the BatchNorm recalibration, drawn from the --data roots as their DIR@K "
                        "weights say (pass the fine-tune's own aggregate so that its batches match the statistics)")
    p.add_argument("-v", "--verbose", action="store_true")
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
            run = train(args.method, args.data, _cfg(args), args.runs, run_name=args.run_name, init=args.init)
            print(run)
        elif args.cmd == "build":
            from .pipeline import build
            rec = build(args.method, args.data, _cfg(args), args.out, args.runs, run_name=args.run_name,
                        init=args.init)
            out = Path(args.out)
            for name in rec["files"]:
                print(out / name)
            print(out / f"{args.method}.json")
            print(f"run {rec['run_dir']} (next round: --init {rec['checkpoint']})")
        elif args.cmd == "blend":
            from .blend import blend
            rec = blend(args.method, args.member, args.data, args.out, args.runs, run_name=args.run_name,
                        bn_frames=args.bn_frames, cfg=_cfg(args))
            out = Path(args.out)
            for name in rec["files"]:
                print(out / name)
            print(out / f"{args.method}.json")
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
        elif args.cmd == "ship":
            from .pipeline import ship
            rec = ship(args.record, args.made_by, _cfg(args), args.models, ship_fp32=args.fp32)
            print(f"{rec['method']}: shipped {', '.join(rec['files'])} into {args.models}")
        elif args.cmd == "diagnose":
            from .diagnose import diagnose
            models = [m.strip() for m in args.models.split(",") if m.strip()]
            print(diagnose(args.data, models, _cfg(args), args.out))
        elif args.cmd == "import-onnx":
            from .data import parse_data_specs
            from .onnx_import import import_onnx
            specs = parse_data_specs(args.data)
            print(import_onnx(args.onnx, [d.path for d in specs], args.out, calib_frames=args.calib_frames,
                              weights=[d.weight for d in specs]))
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
