#!/bin/sh
# qemu-check.sh: the Raspberry Pi 3B build, run on this x86-64 machine under qemu-user.
# .ci/run runs it (--skip-build: the build ran beside the host's); every step passes there.
#
#   deploy/qemu-check.sh [--skip-build] [--skip-tests] [--duration S]
#
# In this order, each step timed (the times are printed at the end):
#   build    deploy/cross-build.sh: the aarch64 binaries, staged in target/pi, packed as
#            target/pi.tar.gz (--skip-build: use the staged tree as it is)
#   tests    every test (lib, tests/ and doc tests) of exo-shared, exo-resample, exo-predict and
#            exo-actuate, built for aarch64 and run under qemu-aarch64-static by the cargo runner
#            (.cargo/config.toml → deploy/qemu-run.sh); the few that cannot run under qemu-user
#            are skipped by name below, with the reason (--skip-tests: none of them)
#   main     the staged aarch64 `exo --duration S` (default 10) on its built-in defaults, its four
#            services aarch64 too, checking its summary as tests/tests/pipeline.rs does on x86:
#            frames, predictions, assist commands, a force error; and that it left no bus files
#   table1   the staged `exo-bench --quick --only table1` under qemu (its times are qemu's, not a Pi's)
#            and the network's arithmetic per prediction (deploy/table1-ops.sh)
#   check-pi the staged deploy/check-pi.sh against the staged tree: the checks that need no board
#            (architecture and userland taken as the Pi's, binaries, the pipeline file through
#            `exo-supervisor --check` under qemu, shared memory) must pass
# Exits non-zero at the first step that fails. Needs the packages of docs/deploy-pi.md §2 (the
# Debian recipe) and jq. Work files: target/qemu-check/.

set -eu

cd "$(dirname "$0")/.."
ROOT=$(pwd)
BUILD=1
TESTS=1
DURATION=10
while [ $# -gt 0 ]; do
    case "$1" in
        --skip-build) BUILD=0; shift ;;
        --skip-tests) TESTS=0; shift ;;
        --duration) [ $# -ge 2 ] || { echo "qemu-check.sh: --duration needs seconds" >&2; exit 2; }
                    DURATION=$2; shift 2 ;;
        -h|--help) sed -n '2,25p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
        *) echo "qemu-check.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done
case "$DURATION" in
    ''|*[!0-9]*) echo "qemu-check.sh: --duration '$DURATION': expected whole seconds" >&2; exit 2 ;;
esac
[ "$DURATION" -ge 5 ] || { echo "qemu-check.sh: --duration $DURATION: at least 5 s" >&2; exit 2; }
for tool in jq aarch64-linux-gnu-gcc; do
    command -v "$tool" >/dev/null 2>&1 || { echo "qemu-check.sh: $tool not found (docs/deploy-pi.md §2)" >&2; exit 1; }
done

STAGED=$ROOT/target/pi/opt/exo
WORK=$ROOT/target/qemu-check
TIMES=""
now() { date +%s; }
step() { STEP=$1; T0=$(now); echo; echo "== qemu-check: $1"; }
done_step() { TIMES="$TIMES$(printf '%-9s %5d s' "$STEP" $(( $(now) - T0 )))
"; }
fail() { echo "qemu-check.sh: $STEP: $*" >&2; exit 1; }

# --- build ---------------------------------------------------------------------------------------
if [ "$BUILD" = 1 ]; then
    step build
    deploy/cross-build.sh
    done_step
fi
[ -x "$STAGED/bin/exo" ] || fail "no staged tree in $STAGED (run without --skip-build)"
rm -rf "$WORK"
mkdir -p "$WORK"

# exo-actuate and its tests need the termios2 shim under qemu 7.2 (see the file)
SHIM=$WORK/termios2-shim.so
aarch64-linux-gnu-gcc -shared -fPIC -O2 -Wall -Wextra -Werror -o "$SHIM" deploy/qemu/termios2-shim.c

# --- tests ---------------------------------------------------------------------------------------
# Tests that cannot run under qemu-user, by source file, each for a reason that holds only here:
#   services/actuate/tests/service.rs  starts the exo-actuate binary as a child process, which
#                                      qemu-user does not emulate without binfmt_misc (the main
#                                      job below runs that binary instead, through wrappers)
QEMU_SKIP="services/actuate/tests/service.rs"
if [ "$TESTS" = 1 ]; then
    step tests
    PKGS="-p exo-shared -p exo-resample -p exo-predict -p exo-actuate"
    # one build of every test target of the four crates (one feature resolution for all)
    # shellcheck disable=SC2086 # one word per package on purpose
    deploy/cross-build.sh cargo test --release $PKGS --lib --bins --tests --no-run --message-format=json \
        > "$WORK/tests.json" || fail "building the tests for aarch64 failed (run the command without --message-format to see why)"
    jq -r 'select(.reason == "compiler-artifact" and .profile.test and .executable != null)
           | [.executable, .target.src_path, .manifest_path] | @tsv' "$WORK/tests.json" |
        sort -u > "$WORK/tests.tsv"
    [ -s "$WORK/tests.tsv" ] || fail "cargo built no test binary"
    ran=0
    failed=""
    # a tab-separated list: executable, source file of the target, Cargo.toml
    while IFS="$(printf '\t')" read -r exe src manifest; do
        rel=${src#"$ROOT"/}
        case " $QEMU_SKIP " in
            *" $rel "*) echo "-- skipped under qemu: $rel (see QEMU_SKIP in $0)"; continue ;;
        esac
        echo "-- $rel under qemu: $(basename "$exe")"
        # like cargo: from the package's directory; the termios2 shim for the serial driver
        if (cd "$(dirname "$manifest")" && RUST_TEST_THREADS=2 EXO_QEMU_PRELOAD=$SHIM "$ROOT/deploy/qemu-run.sh" "$exe" </dev/null); then
            ran=$((ran + 1))
        else
            failed="$failed $rel"
        fi
    done < "$WORK/tests.tsv"
    # shellcheck disable=SC2086
    EXO_QEMU_PRELOAD=$SHIM deploy/cross-build.sh cargo test --release $PKGS --doc ||
        failed="$failed (doc-tests)"
    [ -z "$failed" ] || fail "failed under qemu:$failed"
    echo "qemu-check: $ran test binaries of exo-shared, exo-resample, exo-predict, exo-actuate passed under qemu, and their doc tests"
    done_step
fi

# --- main ----------------------------------------------------------------------------------------
# The staged exo, next to wrappers that start each staged service under qemu: exo finds its
# services next to itself, and a child is not emulated without binfmt_misc.
step main
mkdir -p "$WORK/bin"
cp "$STAGED/bin/exo" "$WORK/bin/exo"
for s in exo-acquire exo-resample exo-predict exo-actuate; do
    preload=""
    [ "$s" = exo-actuate ] && preload="EXO_QEMU_PRELOAD=$SHIM "
    printf '#!/bin/sh\n# %s under qemu (deploy/qemu-check.sh)\n%sexec "%s" "%s" "$@"\n' \
        "$s" "$preload" "$ROOT/deploy/qemu-run.sh" "$STAGED/bin/$s" > "$WORK/bin/$s"
    chmod 755 "$WORK/bin/$s"
done
prefix=q$(printf '%06x%08x' $$ "$(now)")_
out=$WORK/main
set +e
timeout -k 30 -s INT $((DURATION + 120)) deploy/qemu-run.sh "$WORK/bin/exo" --duration "$DURATION" \
    --out "$out" --prefix "$prefix" > "$WORK/main.log" 2>&1
rc=$?
set -e
tail -n 25 "$WORK/main.log"
[ "$rc" = 0 ] || fail "exo --duration $DURATION exited with $rc (log: $WORK/main.log, services: $out/logs/)"
grep -q '== exo summary' "$WORK/main.log" || fail "no summary in $WORK/main.log"
summary=$out/summary.json
[ -r "$summary" ] || fail "$summary missing"
# as tests/tests/pipeline.rs on x86 (more than 1000 frames and predictions in 15 s, i.e. 2/3 of
# the 100 Hz frames; at least one assist command; a force error), scaled to the duration
need=$((DURATION * 100 * 2 / 3))
jq -e --argjson need "$need" '
    (.counts.frames > $need) and (.counts.predictions > $need) and (.counts.commands > 0)
    and (.force.mae_n | type == "number")' "$summary" >/dev/null ||
    fail "summary short of frames > $need, predictions > $need, commands > 0, a force error: $(jq -c '{counts, force}' "$summary")"
left=$(find /dev/shm /tmp/iceoryx2 -name "${prefix}*" 2>/dev/null || true)
[ -z "$left" ] || fail "the main job left bus files: $left"
echo "qemu-check: aarch64 exo, $DURATION s: $(jq -r '.counts | "\(.frames) frames, \(.predictions) predictions, \(.commands) assist commands, \(.motor_starts) motor starts"' "$summary"), force MAE $(jq -r '.force.mae_n' "$summary") N"
done_step

# --- table1 --------------------------------------------------------------------------------------
step table1
deploy/qemu-run.sh "$STAGED/bin/exo-bench" --quick --only table1 --out "$WORK/bench" --json "$WORK/table1.json" \
    > "$WORK/table1.log" 2>&1 || { cat "$WORK/table1.log"; fail "exo-bench --only table1 failed under qemu"; }
sed -n '/Table 1/,/^$/p' "$WORK/table1.log"
deploy/table1-ops.sh "$WORK/table1.json"
done_step

# --- check-pi ------------------------------------------------------------------------------------
# What it can check without the board: this machine is taken for the Pi's (architecture,
# userland), the staged binaries are aarch64 ELF, the staged Pi pipeline passes
# `exo-supervisor --check` (run under qemu), /dev/shm has room. The rest needs the Pi (its
# Bluetooth, ports, clock sync, limits, the user exo) and is only printed.
step check-pi
set +e
EXO_CHECK_MACHINE=aarch64 EXO_CHECK_EXEC="$ROOT/deploy/qemu-run.sh" "$STAGED/bin/check-pi.sh" \
    --bin "$STAGED/bin" --pipeline "$STAGED/share/pipeline-pi.toml" > "$WORK/check-pi.log" 2>&1
rc=$?
set -e
cat "$WORK/check-pi.log"
[ "$rc" -le 1 ] || fail "check-pi.sh exited with $rc"
for c in architecture userland binaries pipeline shm; do
    grep -q "^PASS  $c " "$WORK/check-pi.log" || fail "check-pi.sh: '$c' did not pass against the staged tree"
done
done_step

echo
echo "== qemu-check: passed; seconds per step:"
printf '%s' "$TIMES"
