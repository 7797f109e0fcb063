#!/usr/bin/env bash
# Every test of ppgeo-rt, from a bare machine: Python env, export, Rust build, Rust + Python tests.
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$REPO"
setup_python
export PPGEO_TEST_MODELS="${PPGEO_TEST_MODELS:-$REPO/target-models/untrained}"
export_untrained_if_missing "$PPGEO_TEST_MODELS"
# A copy of the models whose CILRS head outputs NaN, for the daemon's fault tests.
export PPGEO_TEST_NAN_MODELS="$REPO/target-models/nan"
"$PY" tests/fixtures/nan_models.py --models "$PPGEO_TEST_MODELS" --out "$PPGEO_TEST_NAN_MODELS" >/dev/null
build_rust
log "Rust tests (unit, parity, determinism, allocation, end-to-end over iceoryx2 + zenoh)"
cargo test --release --workspace --locked
log "Python tests (export; Python iceoryx2 camera + eclipse-zenoh subscriber against the daemon)"
export PPGEO_BIN="$PPGEO"
"$PY" -m pytest -q export/tests tests/python
