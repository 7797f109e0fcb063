"""onnxruntime latency on the exported models and their golden inputs, served to `ppgeo-bench`.

The bench alternates short batches of onnxruntime runs (this process) with batches of its own
runs of the same network, so that both sides see the same moments of a shared machine; the ratios
it reports are of medians over all batches.

Protocol, one line each way: the bench writes `time KEY THREADS SPIN RUNS` and reads back
`{"ms": [...]}` (RUNS timed runs after 3 warm-up runs the first time that session is used; with
spinning, sent once the pool has stopped spinning), or `{"error": "..."}`. KEY is a model file (`encoder.onnx`, or an export's u8s8 QDQ copy such as
`encoder.u8s8.onnx`: uint8 activations, int8 weights per channel, onnxruntime's fast x86 int8
layout), or `policy` / `policy.u8s8`: the policy tick (encoder + cilrs + planner + motion, all fp32, or with
the u8s8 copies of the encoder and of the motion head where the export wrote them). SPIN is 1 for onnxruntime's default thread spinning between runs, 0
for spinning off. `quit` (or end of input) ends it.
"""
import argparse
import json
import os
import resource
import sys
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
    ins = {
        "encoder.onnx": {"image": image},
        "depth.onnx": {"image": image},
        "motion.onnx": {"feature_map": read(enc["feature_map"])},
        "planner.onnx": {"feature": feature},
        "cilrs.onnx": {"feature": feature, "speed": np.array([[5.0]], np.float32),
                       "command": np.array([[0, 0, 0, 1]], np.float32)},
        "pose.onnx": {"image_pair": np.concatenate([image, read(fx1["input"])], 1)},
    }
    for f in list(ins):
        q = f[:-len(".onnx")] + ".u8s8.onnx"
        if os.path.exists(os.path.join(models, q)):
            ins[q] = ins[f]
    return ins


def session(path, threads, spin):
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.log_severity_level = 3
    # onnxruntime spins its pool's threads between runs by default (faster for one session in a
    # loop, but spinning pools of sessions run back to back compete for the cores): both are timed.
    o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spin else "0")
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])


class Sessions:
    """The sessions of the network being measured, for every thread count and spin setting: a
    request for another network drops them (one network's copies in memory at a time)."""

    def __init__(self, models):
        self.models = models
        self.ins = golden_inputs(models)
        self.family = None
        self.open = {}

    def get(self, file, threads, spin):
        key = (file, threads, spin)
        if key not in self.open:
            self.open[key] = session(os.path.join(self.models, file), threads, spin)
        return self.open[key]

    def runner(self, key, threads, spin):
        """A function running KEY once, and whether its sessions are new (to warm up)."""
        family = "policy" if key.startswith("policy") else key.split(".")[0]
        if family != self.family:
            self.open.clear()
            self.family = family
        fresh = len(self.open)
        if key in ("policy", "policy.u8s8"):
            # The u8s8 tick takes every u8s8 copy the export wrote (the encoder's, the motion
            # head's): what a user of onnxruntime's int8 would run.
            u8s8 = lambda f: f.replace(".onnx", ".u8s8.onnx") if key == "policy.u8s8" else f
            encoder = u8s8("encoder.onnx")
            if encoder not in self.ins:
                raise KeyError(f"{key}: the export wrote no {encoder}")
            motion = u8s8("motion.onnx") if u8s8("motion.onnx") in self.ins else "motion.onnx"
            enc, cilrs, planner, motion = (self.get(f, threads, spin) for f in
                                           (encoder, "cilrs.onnx", "planner.onnx", motion))
            ins = self.ins

            def run():
                feat, fmap = enc.run(None, ins["encoder.onnx"])
                cilrs.run(None, {**ins["cilrs.onnx"], "feature": feat})
                planner.run(None, {"feature": feat})
                motion.run(None, {"feature_map": fmap})
        else:
            if key not in self.ins:
                raise KeyError(f"{key}: no such model in {self.models}")
            s, x = self.get(key, threads, spin), self.ins[key]

            def run():
                s.run(None, x)
        return run, len(self.open) > fresh


def quiesce(step=0.02, limit=1.0):
    """Wait until this process is idle: a spinning pool keeps a core busy for about 50 ms after a
    run, which would slow whatever is timed next (tract's batch, or onnxruntime's own without
    spinning)."""
    waited = 0.0
    while waited < limit:
        r0, t0 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        time.sleep(step)
        r1, t1 = resource.getrusage(resource.RUSAGE_SELF), time.perf_counter()
        waited += t1 - t0
        if (r1.ru_utime - r0.ru_utime + r1.ru_stime - r0.ru_stime) < 0.05 * (t1 - t0):
            return


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", required=True)
    a = p.parse_args()
    sessions = Sessions(a.models)
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] == "quit":
            break
        try:
            _, key, threads, spin, runs = words
            run, fresh = sessions.runner(key, int(threads), spin == "1")
            for _ in range(3 if fresh else 0):
                run()
            ms = []
            for _ in range(int(runs)):
                t = time.perf_counter()
                run()
                ms.append((time.perf_counter() - t) * 1e3)
            if spin == "1":
                quiesce()
            reply = {"ms": ms}
        except Exception as e:  # the bench reports it and stops
            reply = {"error": f"{line.strip()}: {e}"}
        print(json.dumps(reply), flush=True)


if __name__ == "__main__":
    main()
