#!/usr/bin/env bash
# Reproduces docs/RESULTS.md and the bundled model pepnet/assets/pepnet-tiny.{pt,onnx}.
# About 60 minutes on 2 otherwise idle CPU cores (the two splits can run at the same time: SPLITS=random, SPLITS=novel).
set -euo pipefail
cd "$(dirname "$0")/../.."
PEPNET=${PEPNET:-.venv/bin/pepnet}
EPOCHS=${EPOCHS:-12}
WINDOWS=${WINDOWS:-300}
SPLITS=${SPLITS:-random novel}
export OMP_NUM_THREADS=1

$PEPNET benchmark build data/benchmark --duration 10  # 6 sequences, fixed seeds; skips what exists
SEQS=""
for s in shapes_rotation shapes_translation shapes_6dof poster_rotation poster_translation poster_6dof; do
    SEQS="$SEQS data/benchmark/$s"
done
for split in $SPLITS; do
    for model in pepnet-tiny baseline; do  # the same windows, epochs, batch, optimiser: the same budget
        # shellcheck disable=SC2086
        $PEPNET train $SEQS --model $model --split $split --epochs "$EPOCHS" --max-windows "$WINDOWS" \
            --batch-size 32 --seed 0 --threads 1 --out "runs/$model-$split"
        $PEPNET evaluate "runs/$model-$split/best.pt" --out "docs/results/$model-$split"
    done
    $PEPNET benchmark report "docs/results/baseline-$split" "docs/results/pepnet-tiny-$split" \
        --out "docs/results/$split.md"
done
if [[ " $SPLITS " == *" random "* ]]; then
    # Longer budgets: both random-split models resumed from their last epoch to 30, then to 80
    # epochs (each extension follows the cosine of its new length from where it starts);
    # the bundled model is PEPNet-tiny's best of the 80-epoch run.
    for model in pepnet-tiny baseline; do
        from="runs/$model-random"
        for epochs in 30 80; do
            $PEPNET train --resume "$from/last.pt" --epochs $epochs --threads 2 --out "runs/$model-random-$epochs"
            $PEPNET evaluate "runs/$model-random-$epochs/best.pt" --out "docs/results/$model-random-$epochs"
            from="runs/$model-random-$epochs"
        done
    done
    for epochs in 30 80; do
        $PEPNET benchmark report "docs/results/baseline-random-$epochs" "docs/results/pepnet-tiny-random-$epochs" \
            --out "docs/results/random-$epochs.md"
    done
    $PEPNET benchmark bundle runs/pepnet-tiny-random-80/best.pt --assets pepnet/assets
fi
# The floor: the training mean as the prediction for every test window.
.venv/bin/python docs/results/constant_reference.py
