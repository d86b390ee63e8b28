#!/bin/sh
# table1-ops.sh: the arithmetic of one prediction of the paper's network, per row of Table 1,
# and what it means for a Raspberry Pi 3B until someone times it there.
#
#   deploy/table1-ops.sh [REPORT.json]
#
# REPORT.json is exo-bench's report (`exo-bench --only table1 --json FILE`); its rows give the
# n to count for and, next to the counts, the times of the machine that ran it (under qemu
# those are qemu's, not a Pi's). Without a report, the n of Table 1.
#
# The network is Table 1's (tools/bench/src/table1.rs): I = 12 inputs, an LSTM of H = 32, FC
# layers 32 → 16 → 6. exo_predict::lstm::Predictor does, per frame (what exo-predict runs):
#   push_frame   the new frame's input projection: I × 4H multiply-adds
#   predict      n - 1 recurrent steps of H × 4H multiply-adds (the first has h = 0), then the
#                FC layers, 32 × 16 + 16 × 6; and per step 4H gate activations (3H sigmoid,
#                H tanh) and H tanh of the cell: 5H exp-based functions
# and a whole window from scratch adds n - 1 more input projections.
#
# The Pi 3B's Cortex-A53 at 1.2 GHz is in-order with a 64-bit NEON datapath: it retires at
# most one f32 multiply-add per cycle in scalar code and two with NEON (a 128-bit FMLA takes
# two cycles). The estimate below takes 1 multiply-add per cycle (the slower case) and 30
# cycles per exp-based function (the predictor's fast_exp, Cephes' polynomial: about a dozen
# multiply-adds and a float-to-int conversion, then the division of the sigmoid or tanh), and
# ignores memory: the weights (≈ 24 KiB of f32) stay in the caches. It is an estimate of the
# arithmetic, not a measurement: docs/performance.md says how to measure t_dc on the board.

set -eu

I=12 H=32 F=16 O=6
GHZ=1.2 MAC_PER_CYCLE=1 CYCLES_PER_EXP=30

if [ $# -ge 1 ]; then
    command -v jq >/dev/null 2>&1 || { echo "table1-ops.sh: jq not found (sudo apt-get install jq)" >&2; exit 1; }
    [ -r "$1" ] || { echo "table1-ops.sh: $1: not readable" >&2; exit 1; }
    rows=$(jq -r '.table1[] | "\(.n) \(.per_frame_us) \(.paper_pi3b_ms)"' "$1") ||
        { echo "table1-ops.sh: $1: no table1 rows (expected exo-bench's JSON report)" >&2; exit 1; }
    [ -n "$rows" ] || { echo "table1-ops.sh: $1: the table1 part is empty" >&2; exit 1; }
else
    rows="1 - 10
10 - 18
20 - 24
30 - 35
40 - 42"
fi

echo "Table 1's network (I=$I, LSTM H=$H, FC $H-$F-$O): arithmetic per prediction, and the Pi 3B it implies"
echo "(estimate: $MAC_PER_CYCLE multiply-add/cycle, $CYCLES_PER_EXP cycles per exp-based function, $GHZ GHz)"
printf '%4s %14s %14s %10s %16s %14s %12s\n' n "MACs/frame" "MACs/window" "exp/frame" "Pi 3B est. µs" "this run µs" "paper ms"
printf '%s\n' "$rows" | while read -r n us paper; do
    frame=$(( I * 4 * H + (n - 1) * H * 4 * H + H * F + F * O ))
    window=$(( n * I * 4 * H + (n - 1) * H * 4 * H + H * F + F * O ))
    exps=$(( n * 5 * H ))
    est=$(awk -v m="$frame" -v e="$exps" -v g="$GHZ" -v r="$MAC_PER_CYCLE" -v c="$CYCLES_PER_EXP" \
        'BEGIN { printf "%.0f", (m / r + e * c) / (g * 1000) }')
    # the run's time to 0.1 µs (jq prints the float as it is stored)
    case "$us" in
        -) ;;
        *) us=$(awk -v u="$us" 'BEGIN { printf "%.1f", u }') ;;
    esac
    printf '%4s %14s %14s %10s %16s %14s %12s\n' "$n" "$frame" "$window" "$exps" "$est" "$us" "$paper"
done
