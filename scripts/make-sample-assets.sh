#!/usr/bin/env bash
# Makes the shipped sample assets again (about 50 min on 2 cores, most of it
# the tokenizer's 4000 steps at about 1.4 steps/s):
#   assets/datasets/sim-transfer-cube  4 scripted transfer-cube episodes at 320×240
#   assets/tokenizer/sim-small         a `small` tokenizer trained on them (episode 3 held out)
#   assets/policy/sim-tiny             a `tiny` policy trained with its video tokens
#                                      (its tokenizer/ links to the one above)
set -euo pipefail
cd "$(dirname "$0")/.."
bin=${FORESIGHT:-target/release/foresight}
tokenizer_steps=${TOKENIZER_STEPS:-4000}
policy_steps=${POLICY_STEPS:-600}
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT

rm -rf assets/datasets/sim-transfer-cube assets/tokenizer/sim-small assets/policy/sim-tiny
"$bin" run --setup assets/setups/sim-transfer-cube-small.toml --headless \
    --record assets/datasets/sim-transfer-cube --episodes 4 --report "$work/record.json"
"$bin" dataset verify assets/datasets/sim-transfer-cube

"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --config small \
    --out assets/tokenizer/sim-small --steps "$tokenizer_steps" --crop 48x64 --batch-size 2 --lr 3e-3 \
    --checkpoint-every 250 --held-out 1
"$bin" tokenizer eval --checkpoint assets/tokenizer/sim-small --dataset assets/datasets/sim-transfer-cube --json \
    --max-clips 4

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
