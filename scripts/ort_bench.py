"""onnxruntime latency on the exported models and their golden inputs, for `ppgeo-bench`.

Prints JSON: {file: {"1": {"median_ms", "p99_ms"}, "2": {...}}, "policy": {...}} on stdout. When the
export wrote int8 copies (`<net>.int8.onnx`, onnxruntime QDQ), they are timed too, under their own
file names, and "policy.int8" is the policy tick with the int8 encoder.
"""
import argparse
import json
import os
import time

import numpy as np
import onnxruntime as ort


def golden_inputs(models):
    root = os.path.join(models, "golden")
    index = json.load(open(os.path.join(root, "index.json")))
    read = lambda t: np.fromfile(os.path.join(root, t["file"]), "<f4").reshape(t["shape"])
    fx, fx1 = index["fixtures"][0], index["fixtures"][1]
    enc = fx["outputs"]["encoder"]
    image = read(fx["input"])
    feature = read(enc["feature"])
    return {
        "encoder.onnx": {"image": image},
        "depth.onnx": {"image": image},
        "motion.onnx": {"feature_map": read(enc["feature_map"])},
        "planner.onnx": {"feature": feature},
        "cilrs.onnx": {"feature": feature, "speed": np.array([[5.0]], np.float32),
                       "command": np.array([[0, 0, 0, 1]], np.float32)},
        "pose.onnx": {"image_pair": np.concatenate([image, read(fx1["input"])], 1)},
    }


def session(path, threads):
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.log_severity_level = 3
    # Several sessions run back to back (the policy tick): spinning pools would fight for the cores.
    o.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])


def timed(fn, runs):
    for _ in range(3):
        fn()
    ms = []
    for _ in range(runs):
        t = time.perf_counter()
        fn()
        ms.append((time.perf_counter() - t) * 1e3)
    ms.sort()
    return {"median_ms": ms[len(ms) // 2], "p99_ms": ms[round((len(ms) - 1) * 0.99)]}


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--models", required=True)
    p.add_argument("--runs", type=int, default=20)
    a = p.parse_args()
    ins = golden_inputs(a.models)
    for f in list(ins):
        q = f[:-len(".onnx")] + ".int8.onnx"
        if os.path.exists(os.path.join(a.models, q)):
            ins[q] = ins[f]
    out = {}
    for threads in (1, 2):
        sess = {f: session(os.path.join(a.models, f), threads) for f in ins}
        for f, x in ins.items():
            out.setdefault(f, {})[str(threads)] = timed(lambda: sess[f].run(None, x), a.runs)

        def policy(encoder):
            feat, fmap = sess[encoder].run(None, ins["encoder.onnx"])
            sess["cilrs.onnx"].run(None, {**ins["cilrs.onnx"], "feature": feat})
            sess["planner.onnx"].run(None, {"feature": feat})
            sess["motion.onnx"].run(None, {"feature_map": fmap})
        out.setdefault("policy", {})[str(threads)] = timed(lambda: policy("encoder.onnx"), a.runs)
        if "encoder.int8.onnx" in sess:
            out.setdefault("policy.int8", {})[str(threads)] = timed(lambda: policy("encoder.int8.onnx"), a.runs)
    print(json.dumps(out))


if __name__ == "__main__":
    main()
