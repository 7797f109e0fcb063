"""Python peers of the daemon: an iceoryx2 camera publisher (examples/python) feeds `ppgeo run`,
and an eclipse-zenoh subscriber decodes its controls. Real processes, real transports, loopback."""
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from helpers import REPO, models, ppgeo_bin, write_config

sys.path.insert(0, os.path.join(REPO, "examples", "python"))
import camera_publisher  # noqa: E402

PORT = 17481
PREFIX = "ppgeo/test/python"
SERVICE = "ppgeo/test/python/camera"


@pytest.fixture()
def daemon(tmp_path):
    cfg = tmp_path / "config.toml"
    write_config(cfg, {"dir": json.dumps(models()), "service": json.dumps(SERVICE), "prefix": json.dumps(PREFIX),
                       "listen": json.dumps([f"tcp/127.0.0.1:{PORT}"]), "rate_hz": "2.0", "lane_every": "0",
                       "max_frame_age_ms": "1000"})
    p = subprocess.Popen([ppgeo_bin(), "--config", str(cfg), "run"], stderr=open(tmp_path / "daemon.log", "w"))
    yield p
    p.terminate()
    p.wait(timeout=20)


def test_python_camera_and_zenoh_subscriber(daemon):
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT}"]},
                                               "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}))
    controls = []
    with zenoh.open(conf) as session:
        session.declare_subscriber(f"{PREFIX}/control", lambda s: controls.append(json.loads(s.payload.to_bytes())))
        vehicle = session.declare_publisher(f"{PREFIX}/vehicle_state", encoding=zenoh.Encoding.APPLICATION_JSON)
        node, svc, pub = camera_publisher.open_publisher(SERVICE, 640 * 360 * 3)
        yy, xx = np.mgrid[0:360, 0:640]
        frame = np.stack([xx % 256, (yy * 3) % 256, (xx ^ yy) % 256], -1).astype(np.uint8)
        deadline = time.monotonic() + 60
        seq = 0
        while time.monotonic() < deadline and sum(1 for c in controls if not c["failsafe"]) < 3:
            camera_publisher.publish(pub, frame, seq)
            vehicle.put(json.dumps({"speed_mps": 4.0, "command": "STRAIGHT"}))
            seq += 1
            time.sleep(0.1)
        pub.delete()
    policy = [c for c in controls if not c["failsafe"]]
    assert len(policy) >= 3, f"no policy controls from the Python camera; got {controls[-3:]}"
    c = policy[-1]
    assert c["type"] == "control" and c["schema"] == 1 and c["command"] == "STRAIGHT"
    assert -1.0 <= c["steer"] <= 1.0 and 0.0 <= c["throttle"] <= 1.0 and 0.0 <= c["brake"] <= 1.0
    assert c["frame_seq"] < seq and c["capture_ns"] <= c["publish_ns"]
