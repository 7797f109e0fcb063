"""Security basics against the real daemon, on loopback: the example zenoh configs in config/zenoh/
(usrpwd + access control, TLS, mutual TLS + access control by certificate name) and iceoryx2
resource-prefix namespacing. Real processes (`ppgeo run`, `ppgeo camera`), real transports.
Ports 17482-17489 only."""
import json
import os
import subprocess
import threading
import time

import pytest
import zenoh

from helpers import REPO, models, ppgeo_bin, write_config

EXAMPLES = os.path.join(REPO, "config", "zenoh")
PORT_ACL, PORT_TLS, PORT_MTLS, PORT_NS_A, PORT_NS_B = 17482, 17483, 17484, 17485, 17486


# ----------------------------------------------------------------------------------------------
# helpers


def daemon_config(path, *, prefix, service, iceoryx_prefix, listen, zenoh_file=""):
    """The embedded default config with the test's values."""
    return write_config(path, {"dir": json.dumps(models()), "service": json.dumps(service),
                               "iceoryx_prefix": json.dumps(iceoryx_prefix), "prefix": json.dumps(prefix),
                               "listen": json.dumps(listen), "config_file": json.dumps(zenoh_file),
                               "rate_hz": "2.0", "lane_every": "0", "max_frame_age_ms": "1000"})


def example(name, out, replacements):
    """An example zenoh config from config/zenoh/ with its documented placeholders replaced."""
    text = open(os.path.join(EXAMPLES, name)).read()
    for old, new in replacements.items():
        assert old in text, f"{name} no longer contains the placeholder {old!r}"
        text = text.replace(old, new)
    out.write_text(text)
    return str(out)


class Procs:
    """Started processes; all are terminated and waited for at teardown, even on failure."""

    def __init__(self, tmp_path):
        self.tmp_path, self.procs = tmp_path, []

    def start(self, name, *args):
        log = self.tmp_path / f"{name}.log"
        with open(log, "w") as f:
            p = subprocess.Popen([ppgeo_bin(), *args], stdout=subprocess.DEVNULL, stderr=f)
        self.procs.append((name, p, log))
        return p

    def daemon(self, name, cfg):
        return self.start(name, "--config", cfg, "run")

    def camera(self, name, cfg, *extra):
        return self.start(name, "--config", cfg, "camera", "--rate", "10", *extra)

    def logs(self):
        out = []
        for name, p, log in self.procs:
            tail = log.read_text(errors="replace").splitlines()[-8:] if log.exists() else []
            out.append(f"--- {name} (rc {p.poll()}):\n" + "\n".join(tail))
        return "\n".join(out)

    def check_alive(self):
        for name, p, _ in self.procs:
            assert p.poll() is None, f"{name} exited early\n{self.logs()}"

    def stop(self):
        for _, p, _ in self.procs:
            if p.poll() is None:
                p.terminate()
        for _, p, _ in self.procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=10)


@pytest.fixture()
def procs(tmp_path):
    ps = Procs(tmp_path)
    yield ps
    ps.stop()


class Inbox:
    """Messages of one session, by topic (thread-safe: zenoh calls back on its own threads)."""

    def __init__(self, session, prefix, topics=("control", "health")):
        self.lock, self.msgs, self.subs = threading.Lock(), {t: [] for t in topics}, []
        for t in topics:
            self.subs.append(session.declare_subscriber(f"{prefix}/{t}", self._cb(t)))

    def _cb(self, topic):
        def cb(sample):
            m = json.loads(sample.payload.to_bytes())
            with self.lock:
                self.msgs[topic].append((time.monotonic(), m))
        return cb

    def get(self, topic, since=0.0):
        with self.lock:
            return [m for t, m in self.msgs[topic] if t >= since]

    def count(self):
        with self.lock:
            return sum(len(v) for v in self.msgs.values())


def session(endpoint, **extra):
    """A Python peer connected to one endpoint only (no listening, no multicast scouting)."""
    conf = {"mode": "peer", "connect": {"endpoints": [endpoint]}, "listen": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}}
    conf.update(extra)
    return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))


def usrpwd(user, password):
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}}


def tls_client(ca, cert=None, key=None):
    tls = {"root_ca_certificate": ca}
    if cert:
        tls.update(enable_mtls=True, connect_certificate=cert, connect_private_key=key)
    return {"transport": {"link": {"tls": tls}}}


def vehicle_writer(s, prefix):
    return s.declare_publisher(f"{prefix}/vehicle_state", encoding=zenoh.Encoding.APPLICATION_JSON)


def run_for(seconds, until=None, every=None, procs=None):
    """Loop at 10 Hz for at most `seconds`, calling every() each step; stop early when until()."""
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        if every:
            every()
        if until and until():
            return True
        if procs:
            procs.check_alive()
        time.sleep(0.1)
    return bool(until and until())


def policy(controls):
    return [c for c in controls if not c["failsafe"]]


def openssl(*args, cwd):
    r = subprocess.run(["openssl", *args], cwd=cwd, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0, f"openssl {' '.join(args)}: {r.stderr}"


def make_ca(d, name):
    openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key", cwd=d)
    openssl("req", "-x509", "-new", "-key", f"{name}.key", "-sha256", "-days", "2", "-subj", f"/CN={name}",
            "-addext", "basicConstraints=critical,CA:TRUE", "-addext", "keyUsage=critical,keyCertSign,cRLSign",
            "-out", f"{name}.crt", cwd=d)


def make_cert(d, ca, name, cn, server):
    """A leaf certificate signed by `ca`: server (SAN localhost + 127.0.0.1) or client (mTLS)."""
    openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256", "-out", f"{name}.key", cwd=d)
    openssl("req", "-new", "-key", f"{name}.key", "-subj", f"/CN={cn}", "-out", f"{name}.csr", cwd=d)
    ext = ["basicConstraints=critical,CA:FALSE", "keyUsage=critical,digitalSignature"]
    ext += ["extendedKeyUsage=serverAuth", "subjectAltName=DNS:localhost,IP:127.0.0.1"] if server else ["extendedKeyUsage=clientAuth"]
    (d / f"{name}.ext").write_text("\n".join(ext) + "\n")
    openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.crt", "-CAkey", f"{ca}.key", "-CAcreateserial",
            "-sha256", "-days", "2", "-extfile", f"{name}.ext", "-out", f"{name}.crt", cwd=d)
    return str(d / f"{name}.crt"), str(d / f"{name}.key")


def wait_health(inbox, reason, seconds, procs):
    ok = run_for(seconds, until=lambda: any(h["reason"] == reason for h in inbox.get("health")), procs=procs)
    seen = [h["reason"] for h in inbox.get("health")][-5:]
    assert ok, f"no health with reason {reason} within {seconds} s (last: {seen})\n{procs.logs()}"


def assert_writer_rejected(procs, inbox, writers, seconds=4.0):
    """Unauthorised writers put vehicle_state for `seconds`: the daemon must keep reporting
    vehicle_state_absent and publish only failsafe controls."""
    t0 = time.monotonic()
    n = [0]

    def put_all():
        for w, cmd in writers:
            w.put(json.dumps({"speed_mps": 3.0, "command": cmd}))
        n[0] += 1
    run_for(seconds, every=put_all, procs=procs)
    health = inbox.get("health", since=t0 + 0.5)
    assert n[0] >= 20, "the writers did not run"
    assert len(health) >= 4, f"too few health messages while the unauthorised writers ran: {len(health)}"
    assert all(h["reason"] == "vehicle_state_absent" for h in health), \
        f"an unauthorised vehicle_state reached the daemon: {[h['reason'] for h in health]}"
    assert policy(inbox.get("control")) == [], "a non-failsafe control while only unauthorised writers wrote"


def assert_writer_accepted(procs, inbox, writer, command="STRAIGHT", seconds=20.0):
    t0 = time.monotonic()
    ok = run_for(seconds, every=lambda: writer.put(json.dumps({"speed_mps": 3.0, "command": command})),
                 until=lambda: len(policy(inbox.get("control", since=t0))) >= 3, procs=procs)
    got = policy(inbox.get("control", since=t0))
    assert ok, f"the authorised writer's vehicle_state was not accepted: {inbox.get('health')[-1:]}\n{procs.logs()}"
    assert all(c["command"] == command and c["reason"] == "none" for c in got), got[-1]


# ----------------------------------------------------------------------------------------------
# tests


def test_acl_usrpwd_only_vehicle_bus_writes(tmp_path, procs):
    prefix = "ppgeo/test/sec_acl"
    users = tmp_path / "users.txt"
    users.write_text("vehicle-bus:bus-secret\nviewer:viewer-secret\n")
    users.chmod(0o600)
    zfile = example("acl.json5", tmp_path / "acl.json5",
                    {"/etc/ppgeo/zenoh/users.txt": str(users), "ppgeo/ego/": prefix + "/"})
    cfg = daemon_config(tmp_path / "daemon.toml", prefix=prefix, service="ppgeo/test/sec_acl/camera",
                        iceoryx_prefix="ppgeo_test_sec_acl_", listen=[f"tcp/127.0.0.1:{PORT_ACL}"], zenoh_file=zfile)
    procs.daemon("daemon", cfg)
    procs.camera("camera", cfg)  # frames only (no --speed): only the test's vehicle_state decides
    ep = f"tcp/127.0.0.1:{PORT_ACL}"
    with session(ep, **usrpwd("viewer", "viewer-secret")) as viewer, \
            session(ep) as anonymous, \
            session(ep, **usrpwd("vehicle-bus", "wrong-password")) as impostor:
        inbox = Inbox(viewer, prefix)
        anon_inbox, impostor_inbox = Inbox(anonymous, prefix), Inbox(impostor, prefix)
        wait_health(inbox, "vehicle_state_absent", 30, procs)  # authenticated reader gets outputs
        # An authenticated user without the write right, and sessions that failed authentication.
        assert_writer_rejected(procs, inbox, [(vehicle_writer(viewer, prefix), "LEFT"),
                                              (vehicle_writer(anonymous, prefix), "LEFT"),
                                              (vehicle_writer(impostor, prefix), "LEFT")])
        assert anon_inbox.count() == 0, "a session without credentials received outputs"
        assert impostor_inbox.count() == 0, "a session with a wrong password received outputs"
        with session(ep, **usrpwd("vehicle-bus", "bus-secret")) as bus:
            assert_writer_accepted(procs, inbox, vehicle_writer(bus, prefix))


def test_tls_only_clients_trusting_the_ca(tmp_path, procs):
    prefix = "ppgeo/test/sec_tls"
    d = tmp_path / "tls"
    d.mkdir()
    make_ca(d, "ca")
    make_cert(d, "ca", "daemon", "ppgeo-daemon", server=True)
    make_ca(d, "rogue-ca")
    zfile = example("tls.json5", tmp_path / "tls.json5", {"/etc/ppgeo/tls/": f"{d}/"})
    ep = f"tls/127.0.0.1:{PORT_TLS}"
    # tls.json5 allows TLS links only: a plaintext listen endpoint makes the daemon fail at start.
    bad = daemon_config(tmp_path / "tcp.toml", prefix=prefix, service="ppgeo/test/sec_tls/camera",
                        iceoryx_prefix="ppgeo_test_sec_tls_", listen=[f"tcp/127.0.0.1:{PORT_TLS}"], zenoh_file=zfile)
    r = subprocess.run([ppgeo_bin(), "--config", bad, "run", "--ticks", "1"], capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "Unsupported protocol: tcp" in r.stderr, \
        f"daemon listened on plaintext tcp with tls.json5: {r.stderr[-500:]}"

    cfg = daemon_config(tmp_path / "daemon.toml", prefix=prefix, service="ppgeo/test/sec_tls/camera",
                        iceoryx_prefix="ppgeo_test_sec_tls_", listen=[ep], zenoh_file=zfile)
    procs.daemon("daemon", cfg)
    procs.camera("camera", cfg)
    with session(ep, **tls_client(str(d / "ca.crt"))) as good, \
            session(f"tcp/127.0.0.1:{PORT_TLS}") as plain, \
            session(ep, **tls_client(str(d / "rogue-ca.crt"))) as untrusting:
        inbox = Inbox(good, prefix)
        plain_inbox, untrusting_inbox = Inbox(plain, prefix), Inbox(untrusting, prefix)
        wait_health(inbox, "vehicle_state_absent", 30, procs)
        # Both directions over TLS: our vehicle_state in, policy controls out.
        assert_writer_accepted(procs, inbox, vehicle_writer(good, prefix))
        assert len(inbox.get("health")) >= 3
        assert plain_inbox.count() == 0, "a plain tcp client received messages from the TLS port"
        assert untrusting_inbox.count() == 0, "a client not trusting the daemon's CA received messages"


def test_mtls_acl_by_certificate_name(tmp_path, procs):
    prefix = "ppgeo/test/sec_mtls"
    d = tmp_path / "tls"
    d.mkdir()
    make_ca(d, "ca")
    make_cert(d, "ca", "daemon", "ppgeo-daemon", server=True)
    bus = make_cert(d, "ca", "bus", "vehicle-bus", server=False)
    viewer = make_cert(d, "ca", "viewer", "viewer", server=False)
    make_ca(d, "rogue-ca")
    forged = make_cert(d, "rogue-ca", "forged", "vehicle-bus", server=False)
    zfile = example("mtls-acl.json5", tmp_path / "mtls-acl.json5", {"/etc/ppgeo/tls/": f"{d}/", "ppgeo/ego/": prefix + "/"})
    ep = f"tls/127.0.0.1:{PORT_MTLS}"
    cfg = daemon_config(tmp_path / "daemon.toml", prefix=prefix, service="ppgeo/test/sec_mtls/camera",
                        iceoryx_prefix="ppgeo_test_sec_mtls_", listen=[ep], zenoh_file=zfile)
    procs.daemon("daemon", cfg)
    procs.camera("camera", cfg)
    ca = str(d / "ca.crt")
    with session(ep, **tls_client(ca, *viewer)) as v, \
            session(ep, **tls_client(ca)) as nocert, \
            session(ep, **tls_client(ca, *forged)) as forger:
        inbox = Inbox(v, prefix)
        nocert_inbox, forger_inbox = Inbox(nocert, prefix), Inbox(forger, prefix)
        wait_health(inbox, "vehicle_state_absent", 30, procs)
        assert_writer_rejected(procs, inbox, [(vehicle_writer(v, prefix), "LEFT"),
                                              (vehicle_writer(nocert, prefix), "LEFT"),
                                              (vehicle_writer(forger, prefix), "LEFT")])
        assert nocert_inbox.count() == 0, "a client without a certificate received outputs"
        assert forger_inbox.count() == 0, "a client with a certificate from another CA received outputs"
        with session(ep, **tls_client(ca, *bus)) as b:
            assert_writer_accepted(procs, inbox, vehicle_writer(b, prefix))


def test_iceoryx_prefix_keeps_daemons_apart(tmp_path, procs):
    service = "ppgeo/test/sec_ns/camera"  # the same service name for both daemons
    pa, pb = "ppgeo/test/sec_ns_a", "ppgeo/test/sec_ns_b"
    cfg_a = daemon_config(tmp_path / "a.toml", prefix=pa, service=service, iceoryx_prefix="ppgeo_test_ns_a_",
                          listen=[f"tcp/127.0.0.1:{PORT_NS_A}"])
    cfg_b = daemon_config(tmp_path / "b.toml", prefix=pb, service=service, iceoryx_prefix="ppgeo_test_ns_b_",
                          listen=[f"tcp/127.0.0.1:{PORT_NS_B}"])
    procs.daemon("daemon_a", cfg_a)
    procs.daemon("daemon_b", cfg_b)
    procs.camera("camera_a", cfg_a)
    with session(f"tcp/127.0.0.1:{PORT_NS_A}") as sa, session(f"tcp/127.0.0.1:{PORT_NS_B}") as sb:
        a, b = Inbox(sa, pa), Inbox(sb, pb)
        wa, wb = vehicle_writer(sa, pa), vehicle_writer(sb, pb)
        state = json.dumps({"speed_mps": 3.0, "command": "STRAIGHT"})

        def feed():  # both daemons have a fresh vehicle state: only the camera differs
            wa.put(state)
            wb.put(state)
        ok = run_for(30, every=feed, procs=procs,
                     until=lambda: len(policy(a.get("control"))) >= 3 and len(b.get("health")) >= 6)
        assert ok, f"daemon A: {a.get('health')[-1:]}, daemon B: {b.get('health')[-1:]}\n{procs.logs()}"
        assert all(c["frame_seq"] is not None for c in policy(a.get("control")))
        hb = b.get("health")
        assert all(h["reason"] == "camera_absent" for h in hb), f"daemon B saw camera A: {[h['reason'] for h in hb]}"
        assert hb[-1]["counters"]["frames_received"] == 0, hb[-1]["counters"]
        assert policy(b.get("control")) == []
        # Positive control: a camera with B's prefix and the same service name does reach B.
        procs.camera("camera_b", cfg_b)
        t0 = time.monotonic()
        ok = run_for(20, every=feed, procs=procs, until=lambda: len(policy(b.get("control", since=t0))) >= 2)
        assert ok, f"daemon B never received camera B: {b.get('health')[-1:]}\n{procs.logs()}"
