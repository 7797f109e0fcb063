"""Shared by the Python tests that run the daemon: where the `ppgeo` binary and the models are,
and a config derived from config/default.toml."""
import json
import os
import sys

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(REPO, "sim"))
from ppgeo_sim import daemon_config  # noqa: E402  (standard library only)


def ppgeo_bin():
    b = os.environ.get("PPGEO_BIN") or os.path.expanduser("~/.cache/ppgeo-rt/target/release/ppgeo")
    if not os.path.isfile(b):
        pytest.fail(f"ppgeo binary not found at {b}: run bash scripts/test.sh")
    return b


def models():
    m = os.environ.get("PPGEO_TEST_MODELS")
    if not m:
        m = os.path.join(REPO, "target-models", "untrained")
        if not os.path.isdir(m):
            m = os.path.join(REPO, "models")
    m = os.path.abspath(m)
    if not os.path.isfile(os.path.join(m, "manifest.json")):
        pytest.fail(f"no models at {m}: run bash scripts/test.sh")
    return m


def write_config(path, values):
    """config/default.toml with `key = value` lines replaced (values are TOML literals); a key
    it lacks fails the test (sim/ppgeo_sim/daemon_config.py, shared with the closed loop)."""
    return daemon_config.write(path, values)


def ros2_daemon(tmp, port, prefix, domain, namespace, node, camera_args=(), frames=1, extra=None):
    """`ppgeo run` with [ros2] on (4 Hz, no lane) and `ppgeo camera` on `frames` patterned PNGs;
    returns the two processes (the caller terminates them)."""
    import subprocess

    import numpy as np
    from PIL import Image

    cfg = tmp / "config.toml"
    write_config(cfg, {"dir": json.dumps(models()), "service": json.dumps(f"{prefix}/camera"),
                       "prefix": json.dumps(prefix), "listen": json.dumps([f"tcp/127.0.0.1:{port}"]),
                       "rate_hz": "4.0", "lane_every": "0", "max_frame_age_ms": "1000", "enabled": "true",
                       "domain_id": str(domain), "namespace": json.dumps(namespace), "node_name": json.dumps(node),
                       **(extra or {})})
    folder = tmp / "frames"
    folder.mkdir()
    yy, xx = np.mgrid[0:360, 0:640]
    patterns = [np.stack([xx % 256, (yy * 2) % 256, (xx ^ yy) % 256], -1),
                np.stack([(xx * 3) % 256, yy % 256, (xx + yy) % 256], -1)]
    for i in range(frames):
        Image.fromarray(patterns[i % 2].astype(np.uint8)).save(folder / f"{i:03d}.png")
    daemon = subprocess.Popen([ppgeo_bin(), "--config", str(cfg), "run"], stderr=open(tmp / "daemon.log", "w"))
    camera = subprocess.Popen([ppgeo_bin(), "--config", str(cfg), "camera", "--frames", str(folder), "--rate", "10",
                               *camera_args], stderr=open(tmp / "camera.log", "w"))
    return daemon, camera
