"""Time one ONNX model in onnxruntime, one thread, and print one JSON line.

    training/.venv/bin/python tools/ort_bench.py MODEL.onnx [--runs 200] [--warmup 20] [--frames F.npy]

intra_op_num_threads=1, inter_op_num_threads=1, sequential execution, all graph optimizations.
The input is the contract's uint8 NHWC ``image`` (frames from --frames, else seeded noise). Reports
the session load time, p50/p90/mean latency in ms over ``--runs`` runs after ``--warmup`` runs.
"""

from __future__ import annotations

import argparse
import json
import resource
import time

import numpy as np
import onnxruntime as ort


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("model")
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--frames", default="")
    a = ap.parse_args()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 3
    t0 = time.perf_counter()
    sess = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
    load_ms = (time.perf_counter() - t0) * 1e3
    inp = sess.get_inputs()[0]
    shape = [d if isinstance(d, int) else 1 for d in inp.shape]
    if a.frames:
        frames = np.load(a.frames)
    else:
        frames = np.random.default_rng(0).integers(0, 256, size=[8, *shape[1:]], dtype=np.uint8)
    names = [o.name for o in sess.get_outputs()]
    for i in range(a.warmup):
        sess.run(names, {inp.name: frames[i % len(frames)][None]})
    ts = []
    for i in range(a.runs):
        x = frames[i % len(frames)][None]
        t = time.perf_counter()
        sess.run(names, {inp.name: x})
        ts.append((time.perf_counter() - t) * 1e3)
    ts = np.array(ts)
    print(json.dumps({"engine": "onnxruntime", "version": ort.__version__, "model": a.model,
                      "threads": a.threads, "runs": a.runs, "load_ms": round(load_ms, 2),
                      "p50_ms": round(float(np.percentile(ts, 50)), 3),
                      "p90_ms": round(float(np.percentile(ts, 90)), 3),
                      "mean_ms": round(float(ts.mean()), 3),
                      "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}))


if __name__ == "__main__":
    main()
