#!/bin/sh
# cross-build.sh: builds the controller for the Raspberry Pi 3B (aarch64-unknown-linux-gnu) on
# an x86-64 Debian/Ubuntu machine and stages what goes onto the Pi (docs/deploy-pi.md §2-3).
#
#   deploy/cross-build.sh [--out DIR]   build, strip, stage in DIR and pack DIR.tar.gz
#                                       (default DIR: target/pi)
#   deploy/cross-build.sh cargo ARGS…   run `cargo ARGS…` for the Pi in the same environment,
#                                       e.g. `cargo test --release -p exo-predict` (the runner
#                                       of .cargo/config.toml runs the tests under qemu)
#
# The toolchain, either of (EXO_CROSS_TOOLCHAIN=rustup|debian forces one; it says which it used):
#   rustup: rustup target add aarch64-unknown-linux-gnu         (when that target is installed)
#   debian: sudo dpkg --add-architecture arm64 && sudo apt-get update
#           sudo apt-get install rustc-web cargo-web libstd-rust-web-dev:arm64
#           (/usr/bin/rustc and /usr/bin/cargo, whose sysroot has the aarch64 standard library)
# and for both: sudo apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross
# (and qemu-user-static to run the results here: deploy/qemu-run.sh, deploy/qemu-check.sh).
#
# The target directory is $CARGO_TARGET_DIR, default target/cross: apart from the host's target/,
# so a host build and a cross build (maybe by another rustc) never rebuild each other. The
# binaries land in <target dir>/aarch64-unknown-linux-gnu/release, stripped copies and the
# deploy files in DIR:
#   DIR/opt/exo/bin/     exo-supervisor, the four services, exo, exo-ctl, latency-probe,
#                        exo-record, exo-ble-scan, exo-bench, exo-calibrate, check-pi.sh
#   DIR/opt/exo/share/   pipeline-pi.toml, tsnd151.env, systemd/, udev/, limits.d/, sysusers.d/ (copied into
#                        /etc by hand on the first install, so an upgrade never overwrites them)
#   DIR/opt/exo/docs/    deploy-pi.md
# and DIR.tar.gz of it (unpack on the Pi with `sudo tar -C / -xzf pi.tar.gz`).

set -eu

cd "$(dirname "$0")/.."
TARGET=aarch64-unknown-linux-gnu
# the packages of the binaries that go onto the Pi, and the binaries
PACKAGES="exo-supervisor exo-acquire exo-resample exo-predict exo-actuate exo exo-ctl latency-probe exo-record exo-ble-scan exo-bench exo-calibrate"
BINS="exo-supervisor exo-acquire exo-resample exo-predict exo-actuate exo exo-ctl latency-probe exo-record exo-ble-scan exo-bench exo-calibrate"

OUT=target/pi
MODE=pack
while [ $# -gt 0 ]; do
    case "$1" in
        --out) [ $# -ge 2 ] || { echo "cross-build.sh: --out needs a directory" >&2; exit 2; }
               OUT=$2; shift 2 ;;
        cargo) MODE=cargo; shift; break ;;
        -h|--help) sed -n '2,28p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "cross-build.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

command -v aarch64-linux-gnu-gcc >/dev/null ||
    { echo "cross-build.sh: aarch64-linux-gnu-gcc not found (sudo apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross)" >&2; exit 1; }

# --- the toolchain ------------------------------------------------------------------------------
rustup_has_target() {
    command -v rustup >/dev/null 2>&1 && rustup target list --installed 2>/dev/null | grep -qx "$TARGET"
}
debian_has_target() {
    [ -x /usr/bin/rustc ] && [ -x /usr/bin/cargo ] &&
        [ -d "$(/usr/bin/rustc --print sysroot 2>/dev/null)/lib/rustlib/$TARGET/lib" ]
}
TOOLCHAIN=${EXO_CROSS_TOOLCHAIN:-}
if [ -z "$TOOLCHAIN" ]; then
    if rustup_has_target; then TOOLCHAIN=rustup
    elif debian_has_target; then TOOLCHAIN=debian
    else
        cat >&2 <<EOF
cross-build.sh: no Rust toolchain with the $TARGET standard library. Either
  rustup target add $TARGET
or, with Debian's packages (docs/deploy-pi.md §2):
  sudo dpkg --add-architecture arm64 && sudo apt-get update
  sudo apt-get install rustc-web cargo-web libstd-rust-web-dev:arm64
EOF
        exit 1
    fi
fi
case "$TOOLCHAIN" in
    rustup)
        rustup_has_target || { echo "cross-build.sh: EXO_CROSS_TOOLCHAIN=rustup, but rustup has no $TARGET (rustup target add $TARGET)" >&2; exit 1; }
        CARGO=cargo
        RUSTC_USED=$(rustc --version) ;;
    debian)
        debian_has_target || { echo "cross-build.sh: EXO_CROSS_TOOLCHAIN=debian, but /usr/bin/rustc has no $TARGET standard library (sudo apt-get install rustc-web cargo-web libstd-rust-web-dev:arm64)" >&2; exit 1; }
        # Debian's pair, whatever rustup puts first in PATH
        CARGO=/usr/bin/cargo
        export RUSTC=/usr/bin/rustc
        [ -x /usr/bin/rustdoc ] && export RUSTDOC=/usr/bin/rustdoc
        RUSTC_USED="$(/usr/bin/rustc --version) (Debian rustc-web)" ;;
    *) echo "cross-build.sh: EXO_CROSS_TOOLCHAIN='$TOOLCHAIN': expected rustup or debian" >&2; exit 2 ;;
esac
echo "cross-build.sh: toolchain $TOOLCHAIN: $RUSTC_USED, target $TARGET" >&2

# --- the environment of the target ----------------------------------------------------------------
# the linker is in .cargo/config.toml (and here, for a CARGO_HOME config that overrides it); C
# code (libdbus-sys vendored, under btleplug) needs the cross compiler; iceoryx2-pal-posix runs
# bindgen only for QNX, but should it ever do so here it gets the target's headers
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="--sysroot=/usr/aarch64-linux-gnu"
export PKG_CONFIG_ALLOW_CROSS=1
export CARGO_BUILD_TARGET="$TARGET"
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-target/cross}"
# the Pi binaries are stripped: no debug info to build (a third less compile time)
export CARGO_PROFILE_RELEASE_DEBUG="${CARGO_PROFILE_RELEASE_DEBUG:-0}"

if [ "$MODE" = cargo ]; then
    exec "$CARGO" "$@"
fi

pkgs=""
for p in $PACKAGES; do pkgs="$pkgs -p $p"; done
# shellcheck disable=SC2086 # one word per package on purpose
"$CARGO" build --release $pkgs

REL="$CARGO_TARGET_DIR/$TARGET/release"
rm -rf "$OUT"
mkdir -p "$OUT/opt/exo/bin" "$OUT/opt/exo/docs" "$OUT/opt/exo/share"
for b in $BINS; do
    aarch64-linux-gnu-strip -o "$OUT/opt/exo/bin/$b" "$REL/$b"
done
install -m 755 deploy/check-pi.sh "$OUT/opt/exo/bin/check-pi.sh"
cp -R deploy/pipeline-pi.toml deploy/tsnd151.env deploy/systemd deploy/udev deploy/limits.d deploy/sysusers.d "$OUT/opt/exo/share/"
install -m 644 docs/deploy-pi.md "$OUT/opt/exo/docs/"
tar -C "$OUT" -czf "$OUT.tar.gz" opt
echo "built with $TOOLCHAIN ($RUSTC_USED); staged in $OUT, packed as $OUT.tar.gz ($(du -k "$OUT.tar.gz" | cut -f1) KiB):"
(cd "$OUT/opt/exo/bin" && ls -l)
