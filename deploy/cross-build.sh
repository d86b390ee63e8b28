#!/bin/sh
# cross-build.sh: builds the controller for the Raspberry Pi 3B (aarch64-unknown-linux-gnu) on
# an x86-64 Debian/Ubuntu machine and stages what goes onto the Pi (docs/deploy-pi.md §2-3).
#
#   deploy/cross-build.sh [--out DIR]      (default DIR: target/pi)
#
# Needs, once:
#   rustup target add aarch64-unknown-linux-gnu
#   sudo apt-get install gcc-aarch64-linux-gnu libc6-dev-arm64-cross libclang-dev
# The target directory is $CARGO_TARGET_DIR (default target/); the binaries land in
# <target dir>/aarch64-unknown-linux-gnu/release, stripped copies and the deploy files in DIR:
#   DIR/opt/exo/bin/     exo-supervisor, the four services, exo, latency-probe, exo-record,
#                        exo-ble-scan, check-pi.sh
#   DIR/opt/exo/share/   pipeline-pi.toml, tsnd151.env, systemd/, udev/, limits.d/, sysusers.d/ (copied into
#                        /etc by hand on the first install, so an upgrade never overwrites them)
#   DIR/opt/exo/docs/    deploy-pi.md
# and DIR.tar.gz of it (unpack on the Pi with `sudo tar -C / -xzf exo-pi.tar.gz`).

set -eu

cd "$(dirname "$0")/.."
OUT=target/pi
while [ $# -gt 0 ]; do
    case "$1" in
        --out) [ $# -ge 2 ] || { echo "cross-build.sh: --out needs a directory" >&2; exit 2; }
               OUT=$2; shift 2 ;;
        -h|--help) sed -n '2,20p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "cross-build.sh: unknown argument '$1'" >&2; exit 2 ;;
    esac
done

TARGET=aarch64-unknown-linux-gnu
command -v aarch64-linux-gnu-gcc >/dev/null ||
    { echo "cross-build.sh: aarch64-linux-gnu-gcc not found (sudo apt-get install gcc-aarch64-linux-gnu)" >&2; exit 1; }
rustup target list --installed 2>/dev/null | grep -qx "$TARGET" ||
    { echo "cross-build.sh: the Rust target is missing (rustup target add $TARGET)" >&2; exit 1; }

# the linker is in .cargo/config.toml; C code (libdbus-sys vendored, ring-like crates) needs the
# cross compiler, and iceoryx2's bindgen needs the target's headers
export CC_aarch64_unknown_linux_gnu=aarch64-linux-gnu-gcc
export AR_aarch64_unknown_linux_gnu=aarch64-linux-gnu-ar
export CARGO_TARGET_AARCH64_UNKNOWN_LINUX_GNU_LINKER=aarch64-linux-gnu-gcc
export BINDGEN_EXTRA_CLANG_ARGS_aarch64_unknown_linux_gnu="--sysroot=/usr/aarch64-linux-gnu"
export PKG_CONFIG_ALLOW_CROSS=1

cargo build --release --target "$TARGET" --workspace

REL="${CARGO_TARGET_DIR:-target}/$TARGET/release"
rm -rf "$OUT"
mkdir -p "$OUT/opt/exo/bin" "$OUT/opt/exo/docs" "$OUT/opt/exo/share"
for b in exo-supervisor exo-acquire exo-resample exo-predict exo-actuate exo latency-probe exo-record exo-ble-scan; do
    aarch64-linux-gnu-strip -o "$OUT/opt/exo/bin/$b" "$REL/$b"
done
install -m 755 deploy/check-pi.sh "$OUT/opt/exo/bin/check-pi.sh"
cp -R deploy/pipeline-pi.toml deploy/tsnd151.env deploy/systemd deploy/udev deploy/limits.d deploy/sysusers.d "$OUT/opt/exo/share/"
install -m 644 docs/deploy-pi.md "$OUT/opt/exo/docs/"
tar -C "$OUT" -czf "$OUT.tar.gz" opt
echo "staged in $OUT, packed as $OUT.tar.gz:"
(cd "$OUT/opt/exo/bin" && ls -l)
