"""The daemon in a ROS 2 graph as a third-party rmw_zenoh client sees it: PyPI `zenoh-ros2-sdk`
(its own liveliness parser, type hashing, subscriber and publisher with attachments) discovers
the daemon's node and topics, receives its messages, and drives it with a VelocityReport and a
navigation command. Message definitions are given offline (the SDK would otherwise fetch them)."""
import os
import shutil
import time

import pytest

from helpers import REPO, ros2_daemon

PORT = 17495
PREFIX = "ppgeo/test/ros2sdk"
NAMESPACE = "/ppgeo_sdk"
NODE = "ppgeo_rt_sdk"
DOMAIN = 9


@pytest.fixture(scope="module")
def sdk(tmp_path_factory):
    """zenoh_ros2_sdk with its message registry in a folder of the definitions (pkg/msg/Type.msg)."""
    msgs = tmp_path_factory.mktemp("messages")
    src = os.path.join(REPO, "runtime", "src", "ros2", "msg")
    for pkg in os.listdir(src):
        os.makedirs(msgs / pkg / "msg")
        for f in os.listdir(os.path.join(src, pkg)):
            shutil.copy(os.path.join(src, pkg, f), msgs / pkg / "msg" / f)
    import zenoh_ros2_sdk
    zenoh_ros2_sdk.get_registry(str(msgs))
    return zenoh_ros2_sdk


def test_a_third_party_rmw_zenoh_client_discovers_receives_and_drives_the_daemon(tmp_path, sdk):
    # No vehicle state from the camera: the SDK's publisher is the only source.
    daemon, camera = ros2_daemon(tmp_path, PORT, PREFIX, DOMAIN, NAMESPACE, NODE)
    try:
        deadline = time.monotonic() + 60
        topics = {}
        while time.monotonic() < deadline and len(topics) < 7:
            if daemon.poll() is not None:
                pytest.fail("the daemon exited:\n" + (tmp_path / "daemon.log").read_text()[-3000:])
            try:
                topics = dict(sdk.get_topic_names_and_types(domain_id=DOMAIN, router_port=PORT, timeout=1.0))
            except Exception:  # the daemon's session is not up yet
                time.sleep(0.5)
        assert topics == {
            f"{NAMESPACE}/control": ["ackermann_msgs/msg/AckermannDriveStamped"],
            f"{NAMESPACE}/control_cmd": ["autoware_control_msgs/msg/Control"],
            f"{NAMESPACE}/trajectory": ["nav_msgs/msg/Path"],
            f"{NAMESPACE}/ego_motion": ["geometry_msgs/msg/TwistStamped"],
            "/diagnostics": ["diagnostic_msgs/msg/DiagnosticArray"],
            "/vehicle/status/velocity_status": ["autoware_vehicle_msgs/msg/VelocityReport"],
            f"{NAMESPACE}/command": ["std_msgs/msg/String"],
        }, topics
        info = sdk.get_topic_info(f"{NAMESPACE}/control", domain_id=DOMAIN, router_port=PORT, verbose=True)
        assert info.publisher_count == 1
        p = info.publishers[0]
        assert (p.node_name, p.node_namespace) == (NODE, NAMESPACE), p
        vinfo = sdk.get_topic_info("/vehicle/status/velocity_status", domain_id=DOMAIN, router_port=PORT, verbose=True)
        assert vinfo.subscriber_count == 1 and vinfo.subscribers[0].node_name == NODE

        controls, diagnostics, paths = [], [], []
        # The SDK computes each type hash itself from the definitions: its keys must be ours.
        subs = [
            sdk.ROS2Subscriber(f"{NAMESPACE}/control", "ackermann_msgs/msg/AckermannDriveStamped", controls.append,
                               domain_id=DOMAIN, router_port=PORT),
            sdk.ROS2Subscriber("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", diagnostics.append,
                               domain_id=DOMAIN, router_port=PORT),
            sdk.ROS2Subscriber(f"{NAMESPACE}/trajectory", "nav_msgs/msg/Path", paths.append,
                               domain_id=DOMAIN, router_port=PORT),
        ]
        velocity = sdk.ROS2Publisher("/vehicle/status/velocity_status", "autoware_vehicle_msgs/msg/VelocityReport",
                                     domain_id=DOMAIN, router_port=PORT)
        command = sdk.ROS2Publisher(f"{NAMESPACE}/command", "std_msgs/msg/String", domain_id=DOMAIN, router_port=PORT)
        Header = velocity.session_mgr.store.types["std_msgs/msg/Header"]
        Time = velocity.session_mgr.store.types["builtin_interfaces/msg/Time"]
        ok = lambda: [d for d in diagnostics if d.status[0].level == 0]  # noqa: E731
        while time.monotonic() < deadline and len(ok()) < 6:
            command.publish(data="RIGHT")
            velocity.publish(header=Header(stamp=Time(sec=0, nanosec=0), frame_id="base_link"),
                             longitudinal_velocity=4.0, lateral_velocity=0.0, heading_rate=0.0)
            time.sleep(0.1)
        assert len(ok()) >= 6, f"the daemon did not take the SDK's vehicle state: {diagnostics[-1:]}\n" + \
            (tmp_path / "daemon.log").read_text()[-2000:]
        assert all(d.status[0].name == NODE for d in diagnostics)
        assert len(controls) >= 6 and any(c.drive.speed != 0.0 for c in controls)
        assert all(abs(c.drive.steering_angle) <= 0.5 and c.header.frame_id == "base_link" for c in controls)
        assert len(paths) >= 3 and all(len(p.poses) == 6 for p in paths)
        for s in subs + [velocity, command]:
            s.close()
    finally:
        camera.terminate()
        daemon.terminate()
        camera.wait(timeout=20)
        daemon.wait(timeout=20)
