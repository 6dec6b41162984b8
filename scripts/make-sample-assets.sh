#!/usr/bin/env bash
# Makes the shipped sample assets again (about 1.5 hours on 2 cores, most of
# it the tokenizer: 9000 steps on crops at about 3.5 steps/s, then 400 on
# whole frames at about 0.3 steps/s, then a 900-step fine-tune on whole
# frames at about 0.45 steps/s):
#   assets/datasets/sim-transfer-cube  4 scripted transfer-cube episodes at 320×240
#   assets/tokenizer/sim-small         a `small` tokenizer trained on them (episode 3 held out)
#   assets/policy/sim-tiny             a `tiny` policy trained with its video tokens
#                                      (its tokenizer/ links to the one above)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${FORESIGHT:-target/release/foresight}
policy_steps=${POLICY_STEPS:-600}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

rm -rf assets/datasets/sim-transfer-cube assets/tokenizer/sim-small assets/policy/sim-tiny
"$bin" run --setup assets/setups/sim-transfer-cube-small.toml --headless \
    --record assets/datasets/sim-transfer-cube --episodes 4 --report "$work/record.json"
"$bin" dataset verify assets/datasets/sim-transfer-cube

# 9000 steps on 48×64 crops (held-out PSNR 24.4 dB; the mean frame 23.4),
# then 400 on whole 320×240 frames: the mid-block attention and the per-frame
# norms then see the sizes they are evaluated at (100 of those steps alone
# gave 25.2 dB). Resuming stretches the cosine schedule, so --lr sets the
# tail's peak (3e-2 × 0.0045 ≈ 1.4e-4 at step 9000).
tok="$work/tokenizer"
"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --config small \
    --out "$tok" --steps 9000 --crop 48x64 --batch-size 2 --lr 3e-3 --checkpoint-every 500 --held-out 1
"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --out "$tok" --resume \
    --steps 9400 --crop 240x320 --batch-size 1 --lr 3e-2 --checkpoint-every 100 --held-out 1
# Fine-tuned from those weights with a fresh optimiser and a short cosine
# schedule (peak 2e-4) on whole frames: the still stretch at the start of
# the held-out episode went from 25.3 to above the mean frame's 25.5 dB.
"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --init "$tok" --out "$work/tokenizer-ft" \
    --steps 900 --crop 240x320 --batch-size 1 --lr 2e-4 --checkpoint-every 100 --held-out 1
mkdir -p assets/tokenizer
cp -r "$work/tokenizer-ft" assets/tokenizer/sim-small
"$bin" tokenizer eval --checkpoint assets/tokenizer/sim-small --dataset assets/datasets/sim-transfer-cube --json \
    > assets/tokenizer/sim-small/eval.json
cat assets/tokenizer/sim-small/eval.json

"$bin" tokenizer encode --checkpoint assets/tokenizer/sim-small --dataset assets/datasets/sim-transfer-cube \
    --policy tiny --out "$work/tokens"
"$bin" train --dataset assets/datasets/sim-transfer-cube --preset tiny --tokens "$work/tokens" \
    --out assets/policy/sim-tiny --steps "$policy_steps"

# Shipped for inference only: the optimiser moments (twice the weights) stay out.
for d in assets/tokenizer/sim-small assets/policy/sim-tiny; do
    rm -f "$d/optimizer.safetensors"
done
ln -s ../../tokenizer/sim-small assets/policy/sim-tiny/tokenizer
du -sh assets/datasets/sim-transfer-cube assets/tokenizer/sim-small assets/policy/sim-tiny
