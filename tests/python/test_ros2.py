"""The daemon's ROS 2 outputs (`[ros2] enabled = true`), decoded by implementations we did not
write: eclipse-zenoh receives the samples and reads the liveliness graph, rosbags (PyPI) decodes
the CDR with the ROS 2 Jazzy message definitions and computes the RIHS01 type hashes. Every ROS 2
message must equal its JSON twin of the same tick, its key and tokens must follow rmw_zenoh's
format, and every sample must carry rmw_zenoh's 33-byte attachment."""
import json
import threading
import time

import numpy as np
import pytest
import zenoh
from pamoja import ros2 as pamoja_ros2
from rosbags.typesys import Stores, get_typestore, get_types_from_msg

from helpers import ros2_daemon

PORT = 17491
PREFIX = "ppgeo/test/ros2"
NAMESPACE = "/ppgeo_test"
NODE = "ppgeo_rt_test"
DOMAIN = 7

# ackermann_msgs is not in rosbags' stores: its two definitions, as ROS 2 ships them (their
# hashes are checked against ROS 2's own in runtime/src/ros2/typehash.rs).
ACKERMANN = {
    "ackermann_msgs/msg/AckermannDrive": "float32 steering_angle\nfloat32 steering_angle_velocity\n"
                                         "float32 speed\nfloat32 acceleration\nfloat32 jerk\n",
    "ackermann_msgs/msg/AckermannDriveStamped": "std_msgs/Header header\nAckermannDrive drive\n",
}
# Nor are Autoware's (autoware_msgs): as Autoware ships them.
AUTOWARE = {
    "autoware_control_msgs/msg/Lateral": "builtin_interfaces/Time stamp\nbuiltin_interfaces/Time control_time\n"
                                         "float32 steering_tire_angle\nfloat32 steering_tire_rotation_rate\n"
                                         "bool is_defined_steering_tire_rotation_rate\n",
    "autoware_control_msgs/msg/Longitudinal": "builtin_interfaces/Time stamp\nbuiltin_interfaces/Time control_time\n"
                                              "float32 velocity\nfloat32 acceleration\nfloat32 jerk\n"
                                              "bool is_defined_acceleration\nbool is_defined_jerk\n",
    "autoware_control_msgs/msg/Control": "builtin_interfaces/Time stamp\nbuiltin_interfaces/Time control_time\n"
                                         "autoware_control_msgs/Lateral lateral\n"
                                         "autoware_control_msgs/Longitudinal longitudinal\n",
    "autoware_vehicle_msgs/msg/VelocityReport": "std_msgs/Header header\nfloat32 longitudinal_velocity\n"
                                                "float32 lateral_velocity\nfloat32 heading_rate\n",
}
TYPES = {
    "control": "ackermann_msgs/msg/AckermannDriveStamped",
    "autoware_control": "autoware_control_msgs/msg/Control",
    "trajectory": "nav_msgs/msg/Path",
    "ego_motion": "geometry_msgs/msg/TwistStamped",
    "diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
}
TOPICS = {"control": f"{NAMESPACE}/control", "autoware_control": f"{NAMESPACE}/control_cmd", "trajectory": f"{NAMESPACE}/trajectory",
          "ego_motion": f"{NAMESPACE}/ego_motion", "diagnostics": "/diagnostics"}


@pytest.fixture(scope="module")
def typestore():
    ts = get_typestore(Stores.ROS2_JAZZY)
    types = {}
    for name, text in {**ACKERMANN, **AUTOWARE}.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


@pytest.fixture(scope="module")
def run(tmp_path_factory, typestore):
    """A daemon with [ros2] on, a camera, and everything both encodings published for ~6 s."""
    tmp = tmp_path_factory.mktemp("ros2")
    daemon, camera = ros2_daemon(tmp, PORT, PREFIX, DOMAIN, NAMESPACE, NODE, frames=2,
                                 camera_args=["--speed", "6", "--command", "RIGHT"])
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{PORT}"]},
                                               "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}))
    ros, js, lock = [], [], threading.Lock()

    def on_ros(s):
        a = s.attachment.to_bytes() if s.attachment is not None else None
        with lock:
            ros.append((str(s.key_expr), s.payload.to_bytes(), a, time.time_ns()))

    def on_json(s):
        with lock:
            js.append(json.loads(s.payload.to_bytes()))

    try:
        with zenoh.open(conf) as session:
            deadline = time.monotonic() + 60
            subs = []
            while time.monotonic() < deadline:
                try:
                    subs = [session.declare_subscriber(f"{DOMAIN}/**", on_ros),
                            session.declare_subscriber(f"{PREFIX}/*", on_json)]
                    break
                except zenoh.ZError:
                    time.sleep(0.2)
            while time.monotonic() < deadline and sum(1 for m in js if m["type"] == "control" and not m["failsafe"]) < 12:
                time.sleep(0.1)
            # The ROS twins of those ticks may still be on their way: wait for as many diagnostics.
            diagnostics = f"{DOMAIN}/{TOPICS['diagnostics'].strip('/')}/"
            while time.monotonic() < deadline:
                with lock:
                    if sum(1 for k, *_ in ros if k.startswith(diagnostics)) >= 12:
                        break
                time.sleep(0.1)
            tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"@ros2_lv/{DOMAIN}/**") if r.ok]
            zid = str(session.info.peers_zid()[0]) if session.info.peers_zid() else None
            del subs
    finally:
        camera.terminate()
        daemon.terminate()
        camera.wait(timeout=20)
        daemon.wait(timeout=20)
    with lock:
        return {"ros": list(ros), "json": list(js), "tokens": tokens, "zid": zid, "log": (tmp / "daemon.log").read_text()}


def hash_of(typestore, t):
    return typestore.hash_rihs01(t)


def dds(t):
    pkg, _, name = t.split("/")
    return f"{pkg}::msg::dds_::{name}_"


def test_keys_and_type_hashes_are_rmw_zenohs(run, typestore):
    keys = {k for k, *_ in run["ros"]}
    for out, t in TYPES.items():
        want = f"{DOMAIN}/{TOPICS[out].strip('/')}/{dds(t)}/{hash_of(typestore, t)}"
        # The same key as another implementation of rmw_zenoh's key assembly builds it.
        assert pamoja_ros2.entity_key(DOMAIN, TOPICS[out], t, hash_of(typestore, t)) == want
        assert want in keys, f"{out}: no sample on {want}; keys seen: {sorted(keys)}\n{run['log'][-2000:]}"
    assert keys <= {f"{DOMAIN}/{TOPICS[o].strip('/')}/{dds(t)}/{hash_of(typestore, t)}" for o, t in TYPES.items()}


def test_liveliness_tokens_announce_the_node_and_its_publishers(run, typestore):
    tokens = run["tokens"]
    zid = run["zid"]
    assert zid, "the daemon's session is not a peer of ours"
    ns = NAMESPACE.replace("/", "%")
    node = [t for t in tokens if t.split("/")[5:6] == ["NN"]]
    assert node == [f"@ros2_lv/{DOMAIN}/{zid}/0/0/NN/%/{ns}/{NODE}"], tokens
    pubs = {t.split("/")[9]: t for t in tokens if t.split("/")[5:6] == ["MP"]}
    assert len(pubs) == 5, tokens
    for out, t in TYPES.items():
        topic = TOPICS[out].replace("/", "%")
        assert topic == pamoja_ros2.percent_mangle(TOPICS[out]) and dds(t) == pamoja_ros2.dds_type_name(t)
        tok = pubs[topic]
        parts = tok.split("/")
        assert parts[:9] == ["@ros2_lv", str(DOMAIN), zid, "0", parts[4], "MP", "%", ns, NODE], tok
        assert parts[10:] == [dds(t), hash_of(typestore, t), "::,10:,:,:,,"], tok
    assert len({t.split("/")[4] for t in pubs.values()}) == 5, "entity ids are not distinct"
    subs = {t.split("/")[9]: t.split("/")[10:] for t in tokens if t.split("/")[5:6] == ["MS"]}
    assert subs == {"%vehicle%status%velocity_status": [dds(VELOCITY), hash_of(typestore, VELOCITY), "::,10:,:,:,,"],
                    f"{ns}%command": [dds(STRING), hash_of(typestore, STRING), "::,10:,:,:,,"]}, tokens


def test_every_tick_publishes_both_encodings(run):
    """At the rate: one ROS 2 control and one DiagnosticArray per JSON control / health."""
    ros = {out: sum(1 for k, *_ in run["ros"] if k.startswith(f"{DOMAIN}/{TOPICS[out].strip('/')}/")) for out in TYPES}
    js = {t: sum(1 for m in run["json"] if m["type"] == t) for t in ["control", "health", "trajectory"]}
    for out, t in [("control", "control"), ("autoware_control", "control"), ("diagnostics", "health"),
                   ("trajectory", "trajectory")]:
        assert abs(ros[out] - js[t]) <= 1, (ros, js)
    ticks = sorted(m["tick"] for m in run["json"] if m["type"] == "control")
    pubs = sorted(m["publish_ns"] for m in run["json"] if m["type"] == "control")
    period = (pubs[-1] - pubs[0]) / (ticks[-1] - ticks[0]) / 1e9
    assert abs(period - 0.25) < 0.05, f"tick period {period} s at 4 Hz"


def test_every_sample_carries_rmw_zenohs_attachment(run):
    by_key = {}
    for key, _, a, received_ns in run["ros"]:
        assert a is not None and len(a) == 33, f"{key}: attachment {a!r}"
        seq = int.from_bytes(a[:8], "little", signed=True)
        ts = int.from_bytes(a[8:16], "little", signed=True)
        assert a[16] == 16
        assert abs(received_ns - ts) < 2e9, f"source timestamp {ts} is not wall-clock time near {received_ns}"
        by_key.setdefault(key, []).append((seq, a[17:]))
    gids = set()
    for key, seqs in by_key.items():
        numbers = [s for s, _ in seqs]
        assert numbers == list(range(numbers[0], numbers[0] + len(numbers))), f"{key}: sequence {numbers}"
        assert len({g for _, g in seqs}) == 1, f"{key}: GID changes"
        gids.add(seqs[0][1])
    assert len(gids) == len(by_key), "publishers share a GID"


def decoded(run, typestore, out):
    t = TYPES[out]
    return [typestore.deserialize_cdr(p, t) for k, p, *_ in run["ros"] if k.split("/")[-2] == dds(t)
            and k.startswith(f"{DOMAIN}/{TOPICS[out].strip('/')}/")]


def twin(run, kind, stamp_ns, offset_ns):
    """The JSON message of `kind` whose capture (or publish) time is this ROS stamp."""
    best = min((m for m in run["json"] if m["type"] == kind and (kind != "ego_motion" or m["source"] == "MotionHead")),
               key=lambda m: abs((m["capture_ns"] or m["publish_ns"]) + offset_ns - stamp_ns))
    assert abs((best["capture_ns"] or best["publish_ns"]) + offset_ns - stamp_ns) < 20e6, "no JSON twin"
    return best


def stamp(h):
    return h.stamp.sec * 1_000_000_000 + h.stamp.nanosec


VELOCITY = "autoware_vehicle_msgs/msg/VelocityReport"
STRING = "std_msgs/msg/String"


OFFSET = time.time_ns() - time.monotonic_ns()  # CLOCK_REALTIME - CLOCK_MONOTONIC, as the daemon's


def test_control_equals_its_json_twin(run, typestore):
    msgs = decoded(run, typestore, "control")
    assert len(msgs) >= 12
    f32 = np.float32
    for m in msgs:
        j = twin(run, "control", stamp(m.header), OFFSET)
        assert m.header.frame_id == "base_link"
        assert f32(m.drive.steering_angle) == f32(-f32(j["steer"]) * f32(0.5)), (m, j)
        want_speed = 0.0 if j["failsafe"] else j["pred_speed"]
        assert f32(m.drive.speed) == f32(want_speed), (m, j)
        assert (m.drive.acceleration, m.drive.jerk, m.drive.steering_angle_velocity) == (0.0, 0.0, 0.0)
    assert any(not twin(run, "control", stamp(m.header), OFFSET)["failsafe"] for m in msgs)


def test_autoware_control_equals_its_json_twin(run, typestore):
    msgs = decoded(run, typestore, "autoware_control")
    assert len(msgs) >= 12
    f32 = np.float32
    for m in msgs:
        assert m.stamp == m.control_time == m.lateral.stamp == m.longitudinal.stamp
        j = twin(run, "control", stamp(m), OFFSET)
        assert f32(m.lateral.steering_tire_angle) == f32(-f32(j["steer"]) * f32(0.5)), (m, j)
        assert f32(m.longitudinal.velocity) == f32(0.0 if j["failsafe"] else j["pred_speed"]), (m, j)
        assert not (m.lateral.is_defined_steering_tire_rotation_rate or m.longitudinal.is_defined_acceleration
                    or m.longitudinal.is_defined_jerk)


def test_trajectory_equals_its_json_twin(run, typestore):
    msgs = decoded(run, typestore, "trajectory")
    assert len(msgs) >= 10
    for m in msgs:
        j = twin(run, "trajectory", stamp(m.header), OFFSET)
        assert len(m.poses) == 6
        for i, (p, w) in enumerate(zip(m.poses, j["waypoints"])):
            assert (p.pose.position.x, p.pose.position.y, p.pose.position.z) == (np.float32(w[0]), np.float32(w[1]), 0.0)
            assert (p.pose.orientation.x, p.pose.orientation.y, p.pose.orientation.z, p.pose.orientation.w) == (0, 0, 0, 1)
            assert abs(stamp(p.header) - stamp(m.header) - (i + 1) * 0.5e9) < 2


def test_ego_motion_equals_its_json_twin(run, typestore):
    msgs = decoded(run, typestore, "ego_motion")
    assert len(msgs) >= 10
    dt = np.float64(np.float32(0.1))
    for m in msgs:
        j = twin(run, "ego_motion", stamp(m.header), OFFSET)
        lin = [m.twist.linear.x, m.twist.linear.y, m.twist.linear.z]
        ang = [m.twist.angular.x, m.twist.angular.y, m.twist.angular.z]
        assert lin == [np.float64(np.float32(v)) / dt for v in j["translation"]], (m, j)
        assert ang == [np.float64(np.float32(v)) / dt for v in j["axisangle"]], (m, j)


def test_health_equals_its_json_twin(run, typestore):
    msgs = decoded(run, typestore, "diagnostics")
    assert len(msgs) >= 12
    levels = {"OK": 0, "DEGRADED": 1, "FAILSAFE": 2}
    ticks = {m["tick"]: m for m in run["json"] if m["type"] == "health"}
    for m in msgs:
        assert len(m.status) == 1
        s = m.status[0]
        values = {kv.key: kv.value for kv in s.values}
        j = ticks[int(values["tick"])]
        assert s.level == levels[j["state"]] and s.message == j["reason"] and s.name == NODE
        assert s.hardware_id == j["models"] and values["state"] == j["state"] and values["detail"] == j["detail"]
        for k in ["frame_drops", "overruns", "failsafe_ticks", "publish_failures"]:
            assert int(values[k]) == j["counters"][k], k
        for k in ["frame_age_ms", "vehicle_state_age_ms"]:
            if j[k] is None:
                assert values[k] == "", k
            else:
                assert np.float32(values[k]) == np.float32(j[k]), k
        for k in ["tick_ms", "inference_ms", "lateness_ms"]:
            assert np.float32(values[k]) == np.float32(j["latency"][k]), k
    assert {m.status[0].level for m in msgs} >= {0}, "no OK tick"


def attachment(seq, gid=b"\x07" * 16):
    return seq.to_bytes(8, "little", signed=True) + time.time_ns().to_bytes(8, "little", signed=True) + bytes([16]) + gid


def test_vehicle_state_from_ros2_topics_and_bad_samples_counted(tmp_path, typestore):
    """A ROS 2 node's VelocityReport and navigation command drive the daemon (no JSON vehicle
    state at all); malformed samples are counted and ignored."""
    port, prefix = PORT + 1, PREFIX + "/in"
    # No vehicle state from the camera: the ROS 2 topics are the only source.
    daemon, camera = ros2_daemon(tmp_path, port, prefix, DOMAIN, NAMESPACE, NODE, extra={"max_state_age_ms": "600"})
    conf = zenoh.Config.from_json5(json.dumps({"mode": "peer", "connect": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
                                               "listen": {"endpoints": []}, "scouting": {"multicast": {"enabled": False}}}))
    health, controls = [], []
    vkey = f"{DOMAIN}/vehicle/status/velocity_status/{dds(VELOCITY)}/{hash_of(typestore, VELOCITY)}"
    ckey = f"{DOMAIN}/{NAMESPACE.strip('/')}/command/{dds(STRING)}/{hash_of(typestore, STRING)}"
    V = typestore.types[VELOCITY]
    H = typestore.types["std_msgs/msg/Header"]
    T = typestore.types["builtin_interfaces/msg/Time"]
    S = typestore.types[STRING]

    def velocity(speed):
        m = V(header=H(stamp=T(sec=1, nanosec=2), frame_id="base_link"), longitudinal_velocity=speed,
              lateral_velocity=0.0, heading_rate=0.0)
        return bytes(typestore.serialize_cdr(m, VELOCITY))

    def malformed():
        return [h for h in health if h["type"] == "health"][-1]["counters"]["vehicle_state_malformed"]

    try:
        with zenoh.open(conf) as session:
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline:
                try:
                    session.declare_subscriber(f"{prefix}/health", lambda s: health.append(json.loads(s.payload.to_bytes())))
                    session.declare_subscriber(f"{prefix}/control", lambda s: controls.append(json.loads(s.payload.to_bytes())))
                    break
                except zenoh.ZError:
                    time.sleep(0.2)
            seq = 0
            while time.monotonic() < deadline and sum(1 for c in controls if not c["failsafe"]) < 6:
                seq += 1
                session.put(ckey, bytes(typestore.serialize_cdr(S(data="LEFT"), STRING)), attachment=attachment(seq))
                session.put(vkey, velocity(3.5), attachment=attachment(seq, b"\x08" * 16))
                time.sleep(0.1)
            policy = [c for c in controls if not c["failsafe"]]
            assert len(policy) >= 6, f"no policy controls from ROS 2 vehicle state; last {controls[-2:]}\n" + \
                (tmp_path / "daemon.log").read_text()[-2000:]
            assert policy[-1]["command"] == "LEFT"
            assert malformed() == 0

            # Bad samples: each is counted once, none is taken, the daemon goes on.
            wrong_hash = vkey.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64
            good = velocity(3.5)
            absurd = bytearray(good)
            absurd[12:16] = (0x7FFFFFF0).to_bytes(4, "little")  # header.frame_id's length
            nan = velocity(float("nan"))
            bad = [(wrong_hash, good, attachment(100)), (vkey, good[:13], attachment(101)), (vkey, good, None),
                   (vkey, bytes(absurd), attachment(102)), (vkey, nan, attachment(103)),
                   (ckey, bytes(typestore.serialize_cdr(S(data="BACKWARDS"), STRING)), attachment(104)),
                   (vkey, good, attachment(105)[:32])]
            for key, payload, att in bad:
                if att is None:
                    session.put(key, payload)
                else:
                    session.put(key, payload, attachment=att)
            end = time.monotonic() + 10
            while time.monotonic() < end and not (malformed() == len(bad)
                                                  and any(h["reason"] == "vehicle_state_stale" for h in health[-3:])):
                time.sleep(0.1)
            assert malformed() == len(bad), f"{malformed()} of {len(bad)} bad samples counted"
            assert health[-1]["reason"] == "vehicle_state_stale" and health[-1]["state"] == "FAILSAFE", health[-1]
            assert daemon.poll() is None, "the daemon died"
            log = (tmp_path / "daemon.log").read_text()
            assert "ROS 2 input refused" in log, log[-2000:]
    finally:
        camera.terminate()
        daemon.terminate()
        camera.wait(timeout=20)
        daemon.wait(timeout=20)
