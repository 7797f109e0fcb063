#!/usr/bin/env bash
# Static checks of the Rust workspace, run by CI before the tests: formatting, clippy with every
# warning an error, and the API docs with broken links as errors.
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$REPO"
log "cargo fmt --check"
cargo fmt --all -- --check
log "cargo clippy (warnings are errors)"
cargo clippy --release --workspace --all-targets --locked -- -D warnings
log "cargo doc (warnings are errors)"
RUSTDOCFLAGS="-D warnings" cargo doc --release --workspace --no-deps --locked --quiet
