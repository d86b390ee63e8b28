#!/bin/sh
# Per-wearer fine-tuning against a per-wearer model from scratch (docs/results/finetune.md), one
# command:
#   docs/results/finetune.sh [WORKDIR]        (default: out/finetune)
# On exo-sim's default dataset (9 subjects x 10 trials of 30 s), for every subject S:
#   pooled   a model of the 8 other subjects (exo-train --split loso), not trained on S at all;
#   scratch  a model of S's first K trials only (K x 30 s of the new wearer's walking);
#   tuned    the pooled model trained on from those same K trials (exo-train --init);
# all tested on S's trials t05-t10 (4 patterned, 2 random), K = 1, 2, 4. Every training uses
# exo-train's defaults but for --epochs 15 --patience 3 (as exo-eval --quick); the fine-tuning
# uses the same learning rate as the others: nothing here is tuned to the result.
# Prints one markdown row per subject and K, then the means.
set -eu
W=${1:-out/finetune}
mkdir -p "$W"
cargo build --release -p exo-sim -p exo-train --bin exo-sim --bin exo-train
[ -d "$W/sim" ] || ./target/release/exo-sim --out "$W/sim" >/dev/null
T="--patience 3"
# "MAE walking_ms start_ms missed_walking missed_start" from exo-train's summary line ("-" for
# the timing of a model that found no onset at all)
run() {
  # shellcheck disable=SC2086,SC2068
  RUST_LOG=info ./target/release/exo-train --data "$W/sim" $T $@ 2>&1 \
    | sed 's/\x1b\[[0-9;]*m//g' | grep -oE "test MAE.*" | head -1 \
    | sed -E 's/NaN/-/g; s/test MAE ([0-9.]+) N.*\|dt\| ([-0-9]+) ms walking \(([0-9]+) matched, ([0-9]+) missed.*, ([-0-9]+) ms at start \(([0-9]+) matched, ([0-9]+) missed.*/\1 \2 \5 \4 \7/'
}
echo "| subject | K trials | pooled MAE N | scratch MAE N | tuned MAE N | pooled onset walking / start ms | scratch | tuned | missed onsets pooled / scratch / tuned |"
echo "|---|---|---|---|---|---|---|---|---|"
for S in s01 s02 s03 s04 s05 s06 s07 s08 s09; do
  [ -f "$W/pooled-$S.safetensors" ] || run --split loso --test-subjects $S --epochs 15 --out "$W/pooled-$S.safetensors" >/dev/null
  TEST="$S/t05,$S/t06,$S/t07,$S/t08,$S/t09,$S/t10"
  for K in 1 2 4; do
    TRAIN=$(seq -f "$S/t%02g" 1 $K | paste -sd, -)
    P=$(run --split trials --train-trials "$TRAIN" --test-trials "$TEST" \
          --init "$W/pooled-$S.safetensors" --epochs 0 --out "$W/p.safetensors")
    R=$(run --split trials --train-trials "$TRAIN" --test-trials "$TEST" --epochs 15 \
          --out "$W/r.safetensors")
    F=$(run --split trials --train-trials "$TRAIN" --test-trials "$TEST" --epochs 15 \
          --init "$W/pooled-$S.safetensors" --out "$W/f.safetensors")
    echo "$S $K $P $R $F"
  done
done | tee "$W/rows.txt" | awk '{
  printf "| %s | %s | %s | %s | %s | %s / %s | %s / %s | %s / %s | %d / %d / %d |\n", $1, $2, $3, $8, $13, $4, $5, $9, $10, $14, $15, $6+$7, $11+$12, $16+$17
}'
awk 'function add(i, k, c) { if ($i != "-") { t[k, c] += $i; m[k, c]++ } }
  { k = $2; n[k]++
    for (j = 0; j < 3; j++) { o = 3 + 5 * j; mae[k, j] += $o; add(o + 1, k, "w" j); add(o + 2, k, "s" j); miss[k, j] += $(o + 3) + $(o + 4) } }
  function mean(k, c) { return m[k, c] ? sprintf("%.0f", t[k, c] / m[k, c]) : "-" }
  END { for (k = 1; k <= 4; k++) if (n[k]) printf "| **mean of %d** | %d | %.1f | %.1f | %.1f | %s / %s | %s / %s | %s / %s | %d / %d / %d |\n", n[k], k, mae[k, 0] / n[k], mae[k, 1] / n[k], mae[k, 2] / n[k], mean(k, "w0"), mean(k, "s0"), mean(k, "w1"), mean(k, "s1"), mean(k, "w2"), mean(k, "s2"), miss[k, 0], miss[k, 1], miss[k, 2] }' "$W/rows.txt"
