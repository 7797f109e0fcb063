"""The command line: help, argument errors and failures give the documented exit codes."""
import subprocess
import sys


def run(*args):
    return subprocess.run([sys.executable, "-m", "ppgeo_export", *args], capture_output=True, text=True)


def test_help():
    r = run("--help")
    assert r.returncode == 0 and "--untrained" in r.stdout and "lightning-stage1" in r.stdout


def test_no_weights_named_is_a_usage_error():
    r = run("--out", "/tmp/x")
    assert r.returncode == 2 and "--untrained" in r.stderr


def test_missing_checkpoint_fails_cleanly(tmp_path):
    r = run("--out", str(tmp_path / "m"), "--checkpoint", str(tmp_path / "missing.ckpt"))
    assert r.returncode == 1 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_check_frames_need_a_calibration_of_their_own(tmp_path):
    r = run("--out", str(tmp_path / "m"), "--untrained", "--check-frames", str(tmp_path))
    assert r.returncode == 2 and "--check-frames needs --calibration-frames" in r.stderr
    r = run("--out", str(tmp_path / "m"), "--untrained", "--calibration-frames", str(tmp_path),
            "--check-frames", str(tmp_path))
    assert r.returncode == 1 and "another recording" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "m").exists()
