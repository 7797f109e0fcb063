"""Shared by the Python tests that run the daemon: where the `ppgeo` binary and the models are,
and a config derived from config/default.toml."""
import os

import pytest

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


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
    """config/default.toml with `key = value` lines replaced (values are TOML literals). Every
    replaced key must exist, so a renamed key fails the test instead of being ignored."""
    seen, lines = set(), []
    for line in open(os.path.join(REPO, "config", "default.toml")).read().splitlines():
        key = line.split("=")[0].strip()
        if "=" in line and key in values and not line.startswith("#"):
            lines.append(f"{key} = {values[key]}")
            seen.add(key)
        else:
            lines.append(line)
    assert seen == set(values), f"config/default.toml lacks keys {set(values) - seen}"
    path.write_text("\n".join(lines) + "\n")
    return str(path)
