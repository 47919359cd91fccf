#!/usr/bin/env bash
# Reproduces docs/RESULTS.md (the paper's protocol on the simulated benchmark) and the bundled model.
# Every run is resumable: run it again after an interruption and it continues where it stopped.
# On the 2-core development machine the whole of it takes several hours (PEPNet-tiny trains at
# 15-40 windows/s, full PEPNet at 5-10); SEQUENCES and MODELS choose a part of it.
set -euo pipefail
cd "$(dirname "$0")/../.."
PEPNET=${PEPNET:-.venv/bin/pepnet}
SEQUENCES=${SEQUENCES:-shapes_6dof poster_6dof shapes_translation poster_translation shapes_rotation poster_rotation}
MODELS=${MODELS:-baseline baseline-tiny pepnet-tiny}
THREADS=${THREADS:-1}

$PEPNET benchmark build data/bench11   # 6 sequences of 11 s, fixed seeds: >= 2,000 pose windows each
for s in $SEQUENCES; do
    for m in $MODELS; do
        # one network per sequence and model, 20 epochs, batch 32, Adam 1e-3 / 1e-4, cosine, the paper's loss
        $PEPNET benchmark protocol data/bench11 --model "$m" --only "$s" --epochs 20 --threads "$THREADS" --out runs/protocol
    done
done
# full PEPNet on shapes_6dof (what the CPU budget allowed): 6 epochs, then resumed onto a 14-epoch cosine
$PEPNET benchmark protocol data/bench11 --model pepnet --only shapes_6dof --epochs 6 --threads "$THREADS" --out runs/protocol
$PEPNET benchmark protocol data/bench11 --model pepnet --only shapes_6dof --epochs 14 --threads "$THREADS" --out runs/protocol
# full PEPNet on poster_6dof and poster_rotation, 20 epochs
for s in poster_6dof poster_rotation; do
    $PEPNET benchmark protocol data/bench11 --model pepnet --only "$s" --epochs 20 --threads "$THREADS" --out runs/protocol
done
# the novel split (the last 30% in time) on three sequences
for s in shapes_6dof poster_6dof poster_rotation; do
    $PEPNET benchmark protocol data/bench11 --split novel --model baseline --model baseline-tiny --model pepnet-tiny \
        --only "$s" --epochs 20 --threads "$THREADS" --out runs/protocol
done
# ablations on PEPNet-tiny (and the CNNs where they apply), each in its own run folder
A="$PEPNET benchmark protocol data/bench11 --threads $THREADS"
for s in shapes_6dof poster_6dof; do
    $A --model pepnet-tiny --only "$s" --epochs 20 --arch pool=max --out runs/ablation-maxpool
    $A --model pepnet-tiny --only "$s" --epochs 20 --arch temporal=none --out runs/ablation-no-lstm
done
for s in shapes_6dof poster_6dof poster_rotation; do
    $A --model baseline --model baseline-tiny --model pepnet-tiny --only "$s" --epochs 20 --windows stream \
        --out runs/ablation-stream
done
T="--model pepnet-tiny --only shapes_6dof --epochs 20"
$A $T --arch k=16 --out runs/ablation-k16
$A $T --arch 'centroids=[256,128,64]' --out runs/ablation-centroids-half
$A $T --sampling random --out runs/ablation-random-draw
$A $T --arch t_scale=0.5 --out runs/ablation-t-half
$A $T --arch t_scale=2 --out runs/ablation-t-double
$A $T --arch stage_xyz=true --out runs/ablation-stage-xyz
$A $T --jitter 0.002 --out runs/ablation-jitter
$A --model baseline --model pepnet-tiny --only shapes_6dof --epochs 60 --out runs/ablation-epochs60
$A --model baseline --model pepnet-tiny --only shapes_6dof --epochs 20 --init-seed 1 --out runs/spread-seed1
# ablation: the squared loss of the authors' code, both kinds of network, shapes_6dof
$PEPNET benchmark protocol data/bench11 --model pepnet-tiny --model baseline --only shapes_6dof --epochs 20 \
    --loss mse --threads "$THREADS" --out runs/ablation-mse
# tables and learning curves
$PEPNET benchmark protocol data/bench11 --model _ --out runs/protocol --report-only --plots docs/results/curves
$PEPNET benchmark protocol data/bench11 --model _ --out runs/protocol --split novel --report-only \
    --plots docs/results/curves/novel
$PEPNET benchmark protocol data/bench11 --model _ --out runs/ablation-mse --report-only
$PEPNET benchmark protocol data/bench11 --model _ --out runs/ablation-stream --report-only
# the scene benchmark: survey paths through two scenes (16 training and 3 held-out paths of shapes,
# 8 and 3 of poster), then each network trained on K paths and scored on the held-out ones
$PEPNET benchmark scene build data/scenes --scene shapes
$PEPNET benchmark scene build data/scenes --scene poster --paths 8
S="$PEPNET benchmark scene run data/scenes --windows-per-path 400 --epochs 10 --threads $THREADS --out runs/scenes"
$S --scene shapes --paths 16 --model pepnet-tiny
$S --scene shapes --paths 16 --model baseline-tiny --model baseline --seed 0 --seed 1
$S --scene poster --paths 8 --model pepnet-tiny
$S --scene poster --paths 8 --model baseline-tiny --model baseline --seed 0 --seed 1
$S --scene shapes --paths 4 --model pepnet-tiny --model baseline-tiny --model baseline
$S --scene poster --paths 4 --model pepnet-tiny --model baseline-tiny --model baseline
$PEPNET benchmark scene report runs/scenes --plots docs/results/curves/scenes
# the bundled model: PEPNet-tiny trained on the 16 training paths of the shapes scene, and its
# held-out figure (raw and with the SDKs' pose filter), measured on the bundled checkpoint itself
$PEPNET benchmark bundle runs/scenes/shapes/pepnet-tiny-k16-w400-e10-seed0/best.pt --assets pepnet/assets
$PEPNET benchmark scene score pepnet/assets/pepnet-tiny.pt --scenes data/scenes --scene shapes
