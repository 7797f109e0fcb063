#!/usr/bin/env bash
# The vehicle's Debian package: `ppgeo`, its systemd unit, /etc/ppgeo/config.toml, the docs.
#   bash scripts/package.sh                 build it into $CARGO_TARGET_DIR/debian
#   bash scripts/package.sh --install-test  then (root, a Debian machine) install it here, check
#                                           the unit with systemd-analyze, install the test models
#                                           with `ppgeo models install`, run `ppgeo check` as the
#                                           service user, and purge the package again
source "$(dirname "${BASH_SOURCE[0]}")/env.sh"
cd "$REPO"
CARGO_DEB_VERSION=3.8.0
TOOLS="$HOME/.cache/ppgeo-rt/tools"

if [[ "$("$TOOLS/bin/cargo-deb" --version 2>/dev/null)" != *"$CARGO_DEB_VERSION"* ]]; then
    log "installing cargo-deb $CARGO_DEB_VERSION into $TOOLS (once)"
    cargo install cargo-deb --version "$CARGO_DEB_VERSION" --locked --root "$TOOLS" --quiet
fi
# The same build as the tests run (one feature set: no rebuild, and the tested binary is the packaged one).
cargo build --release --workspace --all-targets --locked

# The packaged config: the embedded default, with the models link of the package's store.
assets="$CARGO_TARGET_DIR/release/ppgeo-package"
mkdir -p "$assets"
sed 's|^dir = "models"$|dir = "/var/lib/ppgeo/models"|' config/default.toml > "$assets/config.toml"
grep -q '^dir = "/var/lib/ppgeo/models"$' "$assets/config.toml" || { log "config/default.toml: no 'dir = \"models\"' line to set"; exit 1; }
# Valid as a config (exit 2 would be the config; 1 is the models, which the build machine lacks).
rc=0; "$PPGEO" --config "$assets/config.toml" check >/dev/null 2>&1 || rc=$?
if [[ $rc == 2 ]]; then log "the packaged config is invalid"; "$PPGEO" --config "$assets/config.toml" check; exit 1; fi

out="$CARGO_TARGET_DIR/debian"
mkdir -p "$out"
# Stripped: the build's line tables for dependencies are 240 MB of the 290 MB binary.
deb="$("$TOOLS/bin/cargo-deb" -p ppgeo-cli --no-build --locked --strip --output "$out" --quiet)"
log "package: $deb"
dpkg-deb --info "$deb" | sed -n '/Package:/,/Description:/p' >&2

[[ "${1:-}" == "--install-test" ]] || exit 0

if [[ $EUID -ne 0 ]] || ! command -v dpkg >/dev/null; then
    echo "SKIPPED: package install test (needs root on a Debian machine)"
    exit 0
fi
if ! command -v systemd-analyze >/dev/null; then
    log "installing Debian's systemd (for systemd-analyze verify)"
    apt-get install -y -q systemd >/dev/null
fi
if dpkg -s ppgeo >/dev/null 2>&1; then
    log "ppgeo is installed on this machine already: not touching it"
    echo "SKIPPED: package install test (a ppgeo package is installed here)"
    exit 0
fi
trap 'dpkg --purge ppgeo >/dev/null 2>&1 || true' EXIT
log "installing $deb on this machine (purged again at the end)"
dpkg -i "$deb"
test -x /usr/bin/ppgeo && test -f /etc/ppgeo/config.toml && getent passwd ppgeo >/dev/null
log "systemd-analyze verify the installed unit (any warning fails)"
verify="$(systemd-analyze verify /lib/systemd/system/ppgeo.service 2>&1)"
if [[ -n "$verify" ]]; then echo "$verify" >&2; exit 1; fi
# --threshold is on systemd's internal 0-100 scale: 50 fails an exposure above the 5.0 it prints.
systemd-analyze security --offline=true --threshold=50 /lib/systemd/system/ppgeo.service | tail -1
models="${PPGEO_TEST_MODELS:?set PPGEO_TEST_MODELS to an exported models folder}"
/usr/bin/ppgeo --config /etc/ppgeo/config.toml models install "$models"
/usr/bin/ppgeo --config /etc/ppgeo/config.toml models list
log "ppgeo check as the service user, on the installed models"
(cd /var/lib/ppgeo && runuser -u ppgeo -- /usr/bin/ppgeo --config /etc/ppgeo/config.toml check)
dpkg --purge ppgeo
trap - EXIT
test ! -e /usr/bin/ppgeo && test ! -e /var/lib/ppgeo
log "package install test: passed (installed, unit verified, models installed and checked, purged)"
