"""onnxruntime latency on the exported models and their golden inputs, for `ppgeo-bench`.

Times each fp32 network and, where the export wrote them, the u8s8 QDQ copies (`<net>.u8s8.onnx`:
uint8 activations, int8 weights per channel, onnxruntime's fast x86 int8 layout), at 1 and 2
threads, with onnxruntime's default thread spinning and with spinning off. "policy" is the policy
tick (encoder + cilrs + planner + motion), "policy.u8s8" the same with the u8s8 encoder.

Prints JSON on stdout: {"spin": {file: {"1": {"median_ms", "p99_ms"}, "2": {...}}, ...},
"nospin": {...}}.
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


def session(path, threads, spin):
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.log_severity_level = 3
    # onnxruntime spins its pool's threads between runs by default (faster for one session in a
    # loop, but spinning pools of sessions run back to back compete for the cores): both are timed.
    o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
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
        q = f[:-len(".onnx")] + ".u8s8.onnx"
        if os.path.exists(os.path.join(a.models, q)):
            ins[q] = ins[f]
    out = {}
    for mode, spin in (("spin", True), ("nospin", False)):
        res = out[mode] = {}
        for threads in (1, 2):
            sess = {f: session(os.path.join(a.models, f), threads, spin) for f in ins}
            for f, x in ins.items():
                res.setdefault(f, {})[str(threads)] = timed(lambda: sess[f].run(None, x), a.runs)

            def policy(encoder):
                feat, fmap = sess[encoder].run(None, ins["encoder.onnx"])
                sess["cilrs.onnx"].run(None, {**ins["cilrs.onnx"], "feature": feat})
                sess["planner.onnx"].run(None, {"feature": feat})
                sess["motion.onnx"].run(None, {"feature_map": fmap})
            res.setdefault("policy", {})[str(threads)] = timed(lambda: policy("encoder.onnx"), a.runs)
            if "encoder.u8s8.onnx" in sess:
                res.setdefault("policy.u8s8", {})[str(threads)] = timed(lambda: policy("encoder.u8s8.onnx"), a.runs)
            del sess
    print(json.dumps(out))


if __name__ == "__main__":
    main()
