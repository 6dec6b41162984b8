#!/usr/bin/env bash
# Makes the shipped sample assets again (about 75 min on 2 cores, most of it
# the tokenizer's 6000 steps at about 1.5-2 steps/s):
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

# 4000 steps, then resumed towards 8000 (the cosine schedule stretches). The
# checkpoint kept is step 6000: on the held-out episode it gave 23.9 dB, where
# steps 4000 and 8000 gave 22.9 and 23.0 (the mean frame: 23.4).
tok="$work/tokenizer"
"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --config small \
    --out "$tok" --steps 4000 --crop 48x64 --batch-size 2 --lr 3e-3 --checkpoint-every 250 --held-out 1
"$bin" tokenizer train --dataset assets/datasets/sim-transfer-cube --out "$tok" --resume \
    --steps 8000 --crop 48x64 --batch-size 2 --checkpoint-every 500 &
train=$!
until grep -q '"step": 6000' "$tok/training.json" 2>/dev/null; do sleep 5; done
mkdir -p assets/tokenizer
cp -r "$tok" assets/tokenizer/sim-small
kill "$train"; wait "$train" || true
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
