"""onnxruntime on the CPU: sessions, runs by output name, and the I/O description of a file."""
from __future__ import annotations

import numpy as np
import onnxruntime


def ort_session(model) -> onnxruntime.InferenceSession:
    """A single-threaded CPU session on a path or a serialised model (deterministic, and quiet
    below errors)."""
    opts = onnxruntime.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.log_severity_level = 3
    return onnxruntime.InferenceSession(model, opts, providers=["CPUExecutionProvider"])


def run_ort(sess: onnxruntime.InferenceSession, inputs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Every output of `sess` on `inputs`, by name."""
    names = [o.name for o in sess.get_outputs()]
    return dict(zip(names, sess.run(names, inputs)))


def io_spec(values) -> list[dict]:
    """A session's inputs or outputs as the manifest lists them."""
    return [{"name": v.name, "shape": [int(d) for d in v.shape], "dtype": "f32"} for v in values]
