#!/bin/sh
# qemu-run.sh: runs an aarch64 (Raspberry Pi 3B) program on this machine.
#
#   deploy/qemu-run.sh PROGRAM [ARGS...]
#
# On an aarch64 machine (the Pi itself) it runs PROGRAM directly; elsewhere under
# qemu-aarch64-static (Debian package qemu-user-static) with the target's libraries from
# $QEMU_LD_PREFIX. Default: / when Debian's multiarch libc6:arm64 is installed
# (/lib/ld-linux-aarch64.so.1; the Debian recipe of docs/deploy-pi.md §2 pulls it in with
# libstd-rust-web-dev:arm64), else /usr/aarch64-linux-gnu (libc6-arm64-cross).
#
# Never a mix of the two: with the prefix /usr/aarch64-linux-gnu, ld.so (the cross package's)
# still looks in /lib/aarch64-linux-gnu first, qemu falls back to the host's path there, and
# the multiarch libc.so.6 of another build is loaded beside the cross ld.so. Their private
# state differs: the first pthread_create loops for ever in glibc's stack cache (a C program
# that starts one thread hangs at 100 % CPU; found with qemu's -d in_asm). That was the
# "exo spins after starting 4 services" of the qemu check.
# It is the cargo `runner` of aarch64-unknown-linux-gnu in .cargo/config.toml, so
# `cargo test --target aarch64-unknown-linux-gnu` runs the test binaries under qemu, and the
# wrapper the qemu check (deploy/qemu-check.sh) puts in place of each service binary.
#
# qemu-user runs one program: a process it starts with exec is not emulated unless the kernel's
# binfmt_misc knows qemu, which this script does not need (and a container usually lacks).
# Hence the wrappers of deploy/qemu-check.sh for the processes the main job spawns.
#
# EXO_QEMU_PRELOAD=LIB  preload the aarch64 library LIB into PROGRAM (only under qemu): the
#                       qemu check's termios2 shim for exo-actuate (deploy/qemu/termios2-shim.c)
# EXO_QEMU=PROGRAM      the qemu to use (default qemu-aarch64-static, else qemu-aarch64)

set -eu

[ $# -ge 1 ] || { echo "qemu-run.sh: usage: qemu-run.sh PROGRAM [ARGS...]" >&2; exit 2; }

# qemu says nothing of a program it cannot open: say it here
case "$1" in
    */*) [ -f "$1" ] && [ -x "$1" ] || { echo "qemu-run.sh: $1: not an executable file" >&2; exit 127; } ;;
esac

if [ "$(uname -m)" = aarch64 ]; then
    exec "$@"
fi

QEMU=${EXO_QEMU:-}
if [ -z "$QEMU" ]; then
    for q in qemu-aarch64-static qemu-aarch64; do
        if command -v "$q" >/dev/null 2>&1; then QEMU=$q; break; fi
    done
fi
[ -n "$QEMU" ] || {
    echo "qemu-run.sh: neither qemu-aarch64-static nor qemu-aarch64 found (sudo apt-get install qemu-user-static)" >&2
    exit 127
}
if [ -n "${QEMU_LD_PREFIX:-}" ]; then
    LD_PREFIX=$QEMU_LD_PREFIX
elif [ -e /lib/ld-linux-aarch64.so.1 ] && [ -e /lib/aarch64-linux-gnu/libc.so.6 ]; then
    LD_PREFIX=/
else
    LD_PREFIX=/usr/aarch64-linux-gnu
fi
[ -e "$LD_PREFIX/lib/ld-linux-aarch64.so.1" ] || {
    echo "qemu-run.sh: ${LD_PREFIX%/}/lib/ld-linux-aarch64.so.1 missing: the target's C library is needed (sudo apt-get install libc6:arm64, or libc6-dev-arm64-cross), or set QEMU_LD_PREFIX" >&2
    exit 127
}
if [ -n "${EXO_QEMU_PRELOAD:-}" ]; then
    # an aarch64 library for this program only (deploy/qemu/termios2-shim.c): set in the guest's
    # environment, so this shell and qemu, both x86-64, never try to load it
    exec "$QEMU" -L "$LD_PREFIX" -E "LD_PRELOAD=$EXO_QEMU_PRELOAD" "$@"
fi
exec "$QEMU" -L "$LD_PREFIX" "$@"
