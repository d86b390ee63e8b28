#!/bin/sh
# Every result under docs/results/, one command, from a fresh clone (about 25 min on 2 cores):
#   docs/results/make.sh
# 1. the simulated dataset (exo-sim's defaults: 9 subjects x 10 trials of 30 s) in data/sim;
# 2. the paper's experiment 1 (results.md, figures, metrics.json; exo-eval --sweep --quick) and
#    experiment 2 on the same walks with the hand switch (experiment2/);
# 3. k-fold cross-validation with the project's training defaults and the live predictor:
#    over trials within each subject, over subjects (new wearers), the paper's 8/2 split
#    (kfold-trials.md, kfold-subjects.md, kfold-paper.md);
# 4. the robustness ablation (ablation.sh) and per-wearer fine-tuning (finetune.sh), their
#    tables in out/results/;
# 5. the real Moticon recordings of tests/fixtures/moticon (import, 3-fold over trials) in
#    out/results/moticon.
# crossval.md, experiment2.md, robustness.md, moticon.md and simulator.md are written from these outputs by
# hand (they say what the numbers mean); re-running this script regenerates the numbers.
set -eu
cargo build --release -p exo-sim -p exo-eval -p exo-import -p exo-train
mkdir -p out/results
[ -d data/sim ] || ./target/release/exo-sim --out data/sim
./target/release/exo-eval --data data/sim --out docs/results --sweep --quick
[ -d data/sim-switch ] || ./target/release/exo-sim --out data/sim-switch --switch
./target/release/exo-eval --data data/sim-switch --out docs/results/experiment2 --quick
for over in trials subjects paper; do
  ./target/release/exo-eval kfold --data data/sim --out docs/results --over "$over" --quick
done
docs/results/ablation.sh out/ablation > out/results/ablation.md
docs/results/finetune.sh out/finetune > out/results/finetune.md
rm -rf out/results/moticon-data
./target/release/exo-import moticon --out out/results/moticon-data --subject p01 \
  tests/fixtures/moticon/230927_102114.txt tests/fixtures/moticon/230927_102137.txt \
  tests/fixtures/moticon/230927_102231.txt
./target/release/exo-eval kfold --data out/results/moticon-data --out out/results/moticon \
  --over trials --folds 3
