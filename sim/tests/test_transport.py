"""Which of the daemon's controls lockstep takes for a frame, over a real zenoh session on loopback."""
import json
import time

import zenoh

from ppgeo_sim.drivers import _free_port
from ppgeo_sim.transport import Bus


def test_lockstep_passes_over_failsafes_of_time_and_keeps_the_others():
    port = _free_port()
    daemon = zenoh.open(zenoh.Config.from_json5(json.dumps({
        "mode": "peer", "listen": {"endpoints": [f"tcp/127.0.0.1:{port}"]},
        "scouting": {"multicast": {"enabled": False}}})))
    bus = Bus("test_transport", f"tcp/127.0.0.1:{port}")
    try:
        pub = daemon.declare_publisher("test_transport/control")
        time.sleep(0.5)  # the two peers find each other

        def send(seq, reason, brake):
            pub.put(json.dumps({"frame_seq": seq, "reason": reason, "failsafe": reason != "none", "brake": brake}))

        # frame 1: the stale camera's brake (a fresh map loading), an overrun, a stale state, then
        # the tick on fresh inputs: lockstep takes the last one
        for reason in ("camera_stale", "deadline_overrun", "vehicle_state_stale"):
            send(1, reason, 1.0)
        send(1, "none", 0.25)
        # frame 2: a failsafe about the frame's own outputs is what the policy did: taken
        send(2, "policy_output_invalid", 1.0)
        send(2, "none", 0.5)
        assert bus.control_for(1, 5.0)[0]["brake"] == 0.25
        assert bus.control_for(2, 5.0)[0]["reason"] == "policy_output_invalid"
        # real time applies whatever came last (control_for(2) returns on frame 2's first
        # control: the last one may still be on its way)
        deadline = time.monotonic() + 5.0
        while bus.latest_control[0]["brake"] != 0.5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert bus.latest_control[0]["brake"] == 0.5
    finally:
        bus.close()
        daemon.close()
