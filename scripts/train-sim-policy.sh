#!/usr/bin/env bash
# The recipe of the shipped simulated policies (transfer cube; insertion
# with TASK=insertion), end to end and resumable (run it again after a
# stop: each stage continues where it was):
#
#   1. record   EPISODES scripted demonstrations with the recorder (LeRobotDataset v3)
#   2. tokenizer  train the video tokenizer on all of them (whole frames)
#   3. tokens   cache the video tokens at their size (video.frame_size)
#   4. policy   train in rounds of EVAL_EVERY steps; after each round evaluate
#               in the sim (lockstep, held-out seeds) and keep the best
#   4b. video   (not in the default STAGES) the action-only run goes on with
#               video prediction
#   5. ship     score the best on SHIP_EPISODES held-out seeds and copy it,
#               with its tokenizer, into assets/ (not in the default STAGES)
#
# Everything goes under $WORK (default /var/cache/foresight/sim-policy, or
# sim-insertion for TASK=insertion), outside
# the repository; progress is in $WORK/progress.tsv. Run it under `nice`:
#
#   nice scripts/train-sim-policy.sh              # the recipe
#   ABLATION=1 nice scripts/train-sim-policy.sh   # the same without video prediction
#   STAGES="record tokenizer" scripts/train-sim-policy.sh
#   STAGES=ship scripts/train-sim-policy.sh       # then commit assets/
#   FROM_SHIPPED=1 nice scripts/train-sim-policy.sh  # $WORK lost: go on from assets/
#   TASK=insertion nice scripts/train-sim-policy.sh  # the same recipe on insertion
#   TOKENIZER_INIT=assets/tokenizer/sim-cube …     # the tokenizer fine-tuned from that one
#
# What assets/policy/sim-cube ships: the actions first, then video (4b):
#
#   ABLATION=1 nice scripts/train-sim-policy.sh   # record, tokenizer, 8,000 steps of actions
#   STAGES="tokens video" nice scripts/train-sim-policy.sh
#   STAGES=video VIDEO_WEIGHT=0 nice scripts/train-sim-policy.sh  # its ablation
#   STAGES=ship scripts/train-sim-policy.sh
#
# FROM_SHIPPED=1 starts an empty $WORK from what was shipped: the shipped
# tokenizer is copied (its optimiser state is not shipped, so it is not
# trained further) and the policy warm-starts from the shipped weights and
# step (`train --init`: fresh optimiser moments, the same schedule).
set -euo pipefail
cd "$(dirname "$0")/.."

# The task: its 320×240 setup (recording and evaluation) and the name its
# policy and tokenizer ship under in assets/.
TASK=${TASK:-transfer-cube}
case "$TASK" in
  transfer-cube) SETUP=assets/setups/sim-transfer-cube-small.toml NAME=sim-cube WORK=${WORK:-/var/cache/foresight/sim-policy} ;;
  insertion) SETUP=assets/setups/sim-insertion-small.toml NAME=sim-insertion WORK=${WORK:-/var/cache/foresight/sim-insertion} ;;
  *) echo "TASK=$TASK: transfer-cube or insertion" >&2; exit 2 ;;
esac
EPISODES=${EPISODES:-50}
POLICY_CONFIG=${POLICY_CONFIG:-assets/policy/recipes/sim-cube.json}
TOKENIZER_CONFIG=${TOKENIZER_CONFIG:-assets/tokenizer/recipes/sim-cube.json}
TOKENIZER_STEPS=${TOKENIZER_STEPS:-2500}
# The recipe's own schedule length unless POLICY_STEPS says otherwise.
POLICY_STEPS=${POLICY_STEPS:-$(python3 -c "import json; print(json.load(open('$POLICY_CONFIG'))['train']['steps'])")}
EVAL_EVERY=${EVAL_EVERY:-2000}
# 20, not 10: the 120×160 checkpoint won its rounds at 3 of 10 and scored
# 2 of 50 on fresh seeds; 10 episodes are too few to rank rounds on.
EVAL_EPISODES=${EVAL_EPISODES:-20}
SHIP_EPISODES=${SHIP_EPISODES:-50}
STAGES=${STAGES:-record tokenizer tokens policy}
# Threads of a training run: each takes a part of the batch
# (docs/performance.md). 1 leaves the other core to a second run.
TRAIN_THREADS=${TRAIN_THREADS:-2}
RUN=policy
[ -n "${ABLATION:-}" ] && RUN=policy-no-video

mkdir -p "$WORK"
target_dir=$(cargo metadata --format-version 1 --no-deps | python3 -c 'import json,sys; print(json.load(sys.stdin)["target_directory"])')
bin=${FORESIGHT_BIN:-$target_dir/release/foresight}
if [ ! -x "$bin" ]; then
  scripts/bootstrap.sh
  cargo build --release -p foresight
fi
log() { printf '%s\t%s\n' "$(date -u +%FT%TZ)" "$*" | tee -a "$WORK/progress.tsv"; }
want() { [[ " $STAGES " == *" $1 "* ]]; }
# The step a checkpoint directory was saved at (0 when it has none).
step_of() { python3 -c "import json; print(json.load(open('$1/training.json'))['step'])" 2>/dev/null || echo 0; }

# 1. Demonstrations: the scripted operator, seeds 0 … EPISODES-1, 240×320.
data=$WORK/data
if want record; then
  have=$(python3 -c "import json; print(json.load(open('$data/meta/info.json'))['total_episodes'])" 2>/dev/null || echo 0)
  if [ "$have" -lt "$EPISODES" ]; then
    # A partial recording would repeat seeds when appended to: start again.
    rm -rf "$data"
    sed -e 's/^crf = .*/crf = 18/' -e "0,/^name = /s/^name = .*/name = \"$NAME-recording\"/" "$SETUP" >"$WORK/record-setup.toml"
    log record "$EPISODES episodes"
    # The run's own checks (stalls, tracking) can fail on a loaded machine
    # without harm to the data; the dataset is verified next either way.
    "$bin" run --setup "$WORK/record-setup.toml" --headless --record "$data" --episodes "$EPISODES" \
      --report "$WORK/record-report.json" || log record "the run reported failures (see $WORK/record-report.json)"
  fi
  "$bin" dataset verify "$data"
  log record done "$("$bin" dataset info "$data" | awk "NR == 1")"
fi

# 2. The tokenizer, on every episode's whole frames at the size of the
#    policy's video tokens (video.frame_size, else its observation's size):
#    TOKENIZER_STEPS with moving pixels weighted 11×, then (TUNE_STEPS > 0)
#    fine-tuned with them weighted 31×, after which it keeps the cube.
TOKENIZER_TUNE_STEPS=${TOKENIZER_TUNE_STEPS:-6000}
TOKENIZER_TUNE_MOVING_WEIGHT=${TOKENIZER_TUNE_MOVING_WEIGHT:-30}
base_tok=$WORK/tokenizer
tok=$base_tok
tokens=$WORK/tokens
if [ "$TOKENIZER_TUNE_STEPS" -gt 0 ]; then
  tok=$WORK/tokenizer-tuned
  tokens=$WORK/tokens-tuned
fi
size=$(python3 -c "
import json
c = json.load(open('$POLICY_CONFIG'))
h, w = c['video'].get('frame_size') or (c['image_height'], c['image_width'])
print(f'{h}x{w}')")
# tokenizer_train DIR STEPS LR MOVING_WEIGHT [--init FROM]: to STEPS, resumed when DIR has a checkpoint.
tokenizer_train() {
  local dir=$1 steps=$2 lr=$3 weight=$4
  shift 4
  local from=()
  if [ -f "$dir/training.json" ]; then from=(--resume); else from=("$@"); fi
  if [ "$(step_of "$dir")" -lt "$steps" ]; then
    log "$(basename "$dir")" "from step $(step_of "$dir") to $steps, moving pixels weighted $((weight + 1))×"
    # Whole frames at the policy's size, clips of 9.
    "$bin" tokenizer train --dataset "$data" --config "$TOKENIZER_CONFIG" --out "$dir" --steps "$steps" \
      --frame-size "$size" --crop "$size" --batch-size 2 --lr "$lr" --moving-weight "$weight" \
      --held-out 1 --checkpoint-every 250 "${from[@]}"
  fi
}
if want tokenizer; then
  if [ -n "${FROM_SHIPPED:-}" ]; then
    if [ ! -d "$tok" ]; then
      mkdir -p "$tok"
      cp assets/tokenizer/$NAME/{config.json,model.safetensors,held_out.json,train_options.json,training.json} "$tok/"
      log tokenizer "copied the shipped one (step $(step_of "$tok"))"
    fi
  else
    # TOKENIZER_INIT=DIR: no first part; the fine-tune starts from DIR (the
    # transfer-cube tokenizer for insertion: the same table, arms and camera).
    init_tok=${TOKENIZER_INIT:-$base_tok}
    if [ -z "${TOKENIZER_INIT:-}" ]; then
      tokenizer_train "$base_tok" "$TOKENIZER_STEPS" 2e-3 10
    fi
    if [ "$tok" != "$base_tok" ]; then
      tokenizer_train "$tok" "$TOKENIZER_TUNE_STEPS" 1e-3 "$TOKENIZER_TUNE_MOVING_WEIGHT" --init "$init_tok"
    fi
  fi
  "$bin" tokenizer eval --checkpoint "$tok" --dataset "$data" --json | tee "$WORK/tokenizer-eval.json"
  log tokenizer done "$(cat "$WORK/tokenizer-eval.json")"
fi

# 3. The policy's video-token targets (of the tokenizer above).
if want tokens && [ -z "${ABLATION:-}" ] && [ ! -f "$tokens/.done" ]; then
  log tokens encoding
  "$bin" tokenizer encode --checkpoint "$tok" --dataset "$data" --policy "$POLICY_CONFIG" --out "$tokens"
  touch "$tokens/.done"
fi

# 4. The policy, evaluated every EVAL_EVERY steps; the best checkpoint kept.
ckpt=$WORK/$RUN
best=$WORK/$RUN-best
# The score: success rate, then the mean highest reward (how far episodes
# got: 1 touched, 2 lifted, 3 both grippers, 4 transferred), so that early
# rounds without a success still rank.
score_of() {
  python3 -c "
import json
t = json.load(open('$1'))['task']
r = [e['max_reward'] for e in t['results']]
print(f\"{t['success_rate']:.3f} {sum(r) / len(r):.3f}\")" 2>/dev/null || echo "0 0"
}
# Scores checkpoint $2, trained to step $3, as a round of run $1, and keeps
# it as $4 if it beats the best so far. A loaded machine can fail a run's
# own checks (a stall) and still score every episode; no report at all (the
# setup's world held by another run of it, say) stops the script, and the
# round waits for the next start ($WORK/$1-eval-$3.pending).
score_round() {
  local run=$1 ckpt=$2 step=$3 best=$4 score best_score
  local report=$WORK/$run-eval-$step.json
  rm -f "$report"
  "$bin" eval --setup "$SETUP" --policy "$ckpt" --episodes "$EVAL_EPISODES" \
    --imagine-hz 0 --report "$report" >"$WORK/$run-eval-$step.log" 2>&1 || true
  if [ ! -f "$report" ]; then
    tail -5 "$WORK/$run-eval-$step.log" >&2
    echo "$run: step $step's evaluation wrote no report (its log: $WORK/$run-eval-$step.log); the next start scores it" >&2
    exit 1
  fi
  score=$(score_of "$report")
  best_score=$(cat "$best/score" 2>/dev/null || echo "-1 -1")
  log "$run" "step $step success, mean max reward: $score (best $best_score)"
  if python3 -c "import sys; sys.exit(0 if tuple(map(float, '$score'.split())) > tuple(map(float, '$best_score'.split())) else 1)"; then
    rm -rf "$best.tmp" && cp -rL "$ckpt" "$best.tmp" && echo "$score" >"$best.tmp/score"
    rm -rf "$best" && mv "$best.tmp" "$best"
  fi
  rm -f "$WORK/$run-eval-$step.pending"
}

# Rounds of training on checkpoint $2 up to step $3, one evaluation every
# $4 steps, the best round kept in $5; $1 names the run in progress.tsv.
# The rest goes to `train`: the token cache, when the run predicts video.
train_rounds() {
  local run=$1 ckpt=$2 total=$3 every=$4 best=$5
  shift 5
  while :; do
    local step next init=()
    step=$(step_of "$ckpt")
    [ -f "$WORK/$run-eval-$step.pending" ] && score_round "$run" "$ckpt" "$step" "$best"
    if [ "$step" -eq 0 ] && [ -n "${FROM_SHIPPED:-}" ] && [ -z "${ABLATION:-}" ]; then
      init=(--init "assets/policy/$NAME")
      step=$(python3 -c "import json; print(json.load(open('assets/policy/$NAME/training.json'))['step'])")
      log "$run" "warm start from assets/policy/$NAME at step $step"
    fi
    [ "$step" -ge "$total" ] && break
    # The next multiple of $every: a run resumed from a checkpoint between
    # rounds (saved every checkpoint_every steps) keeps its rounds where they were.
    next=$(((step / every + 1) * every))
    [ "$next" -gt "$total" ] && next=$total
    # One learning-rate schedule over all $total steps; each round stops at the next evaluation.
    if [ ${#init[@]} -gt 0 ]; then
      RAYON_NUM_THREADS=$TRAIN_THREADS "$bin" train --dataset "$data" "${init[@]}" --out "$ckpt" --steps "$total" --until "$next" "$@"
    elif [ "$step" -eq 0 ]; then
      RAYON_NUM_THREADS=$TRAIN_THREADS "$bin" train --dataset "$data" --config "$POLICY_CONFIG" --out "$ckpt" --steps "$total" --until "$next" "$@"
    else
      RAYON_NUM_THREADS=$TRAIN_THREADS "$bin" train --dataset "$data" --out "$ckpt" --resume --steps "$total" --until "$next" "$@"
    fi
    [ $# -gt 0 ] && ln -sfn "$tok" "$ckpt/tokenizer"
    touch "$WORK/$run-eval-$next.pending"
    score_round "$run" "$ckpt" "$next" "$best"
  done
}
if want policy; then
  if [ -n "${FROM_SHIPPED:-}" ] && [ -z "${ABLATION:-}" ] && [ ! -d "$best" ]; then
    # The shipped checkpoint is the best so far, scored as a round is.
    "$bin" eval --setup "$SETUP" --policy "assets/policy/$NAME" \
      --episodes "$EVAL_EPISODES" --imagine-hz 0 --report "$WORK/$RUN-eval-shipped.json" >/dev/null 2>&1 || true
    rm -rf "$best.tmp" && cp -rL "assets/policy/$NAME" "$best.tmp" && rm -rf "$best.tmp/tokenizer"
    score_of "$WORK/$RUN-eval-shipped.json" >"$best.tmp/score" && mv "$best.tmp" "$best"
    log "$RUN" "shipped checkpoint: success, mean max reward: $(cat "$best/score")"
  fi
  token_args=(--tokens "$tokens")
  [ -n "${ABLATION:-}" ] && token_args=()
  train_rounds "$RUN" "$ckpt" "$POLICY_STEPS" "$EVAL_EVERY" "$best" "${token_args[@]}"
fi

# 4b. Video prediction last (STAGES=video, after ABLATION=1's policy stage,
#     which trains the actions alone): its last checkpoint trains on for
#     VIDEO_STEPS more steps with the video-token loss at VIDEO_WEIGHT. One
#     cosine schedule spans both parts and AdamW's moments carry over, so
#     the second part runs at the schedule's tail (2e-5 falling to 0). The
#     checkpoint's statistics were taken without tokens: the tokens are
#     learnt as the tokenizer gives them (FSQ levels in [-1, 0.75]), at
#     training and inference alike. VIDEO_WEIGHT=0 is the ablation: the same
#     steps without video. What assets/policy/sim-cube ships (README there).
VIDEO_STEPS=${VIDEO_STEPS:-2000}
VIDEO_WEIGHT=${VIDEO_WEIGHT:-0.2}
VIDEO_EVAL_EVERY=${VIDEO_EVAL_EVERY:-1000}
late_run=policy-video-last
python3 -c "import sys; sys.exit(0 if float('$VIDEO_WEIGHT') > 0 else 1)" || late_run=policy-no-video-last
if want video; then
  from=$WORK/policy-no-video
  late=$WORK/$late_run
  total=$((POLICY_STEPS + VIDEO_STEPS))
  if [ ! -d "$late" ]; then
    step=$(step_of "$from")
    if [ "$step" -lt "$POLICY_STEPS" ]; then
      echo "$from is at step $step of $POLICY_STEPS: run ABLATION=1 scripts/train-sim-policy.sh first" >&2
      exit 1
    fi
    rm -rf "$late.tmp" && cp -r "$from" "$late.tmp"
    python3 - "$late.tmp/config.json" "$VIDEO_WEIGHT" "$total" <<'PY'
import json, sys
path, weight, total = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
c = json.load(open(path))
c["train"]["token_loss_weight"] = weight
c["train"]["steps"] = total
json.dump(c, open(path, "w"), indent=2)
PY
    mv "$late.tmp" "$late"
    log "$late_run" "from $from at step $step, token loss weight $VIDEO_WEIGHT, to step $total"
  fi
  late_args=(--tokens "$tokens")
  [ "$late_run" = policy-no-video-last ] && late_args=()
  train_rounds "$late_run" "$late" "$total" "$VIDEO_EVAL_EVERY" "$late-best" "${late_args[@]}"
fi

# 5. Ship: the best checkpoint scored on fresh seeds (after the ones rounds
#    chose it on), with its tokenizer, into assets/: the video-last run's
#    when there is one, else the policy stage's. The ablation (of the same
#    recipe) is scored the same way but not shipped.
if want ship; then
  seed=200000
  [ -d "$WORK/policy-video-last-best" ] && best=$WORK/policy-video-last-best
  ablation_best=$WORK/policy-no-video-best
  [ -d "$WORK/policy-no-video-last-best" ] && ablation_best=$WORK/policy-no-video-last-best
  if [ -d "$ablation_best" ]; then
    "$bin" eval --setup "$SETUP" --policy "$ablation_best" --episodes "$SHIP_EPISODES" \
      --seed "$seed" --imagine-hz 0 --report "$WORK/policy-no-video-ship-eval.json" >/dev/null
    log ship "no video prediction: $(python3 -c "import json; print(json.load(open('$WORK/policy-no-video-ship-eval.json'))['task']['success_rate'])")"
  fi
  [ -n "${ABLATION:-}" ] && exit 0
  dest=assets/policy/$NAME
  tdest=assets/tokenizer/$NAME
  # The READMEs beside the artefacts (and their pictures) are made by hand: they stay.
  for d in "$dest" "$tdest"; do
    mkdir -p "$d"
    find "$d" -mindepth 1 -maxdepth 1 ! -name README.md ! -name '*.png' -exec rm -rf {} +
  done
  cp "$best"/{config.json,model.safetensors,stats.json,training.json,training_data.json} "$dest/"
  cp "$tok"/{config.json,model.safetensors,held_out.json,train_options.json,training.json} "$tdest/"
  cp "$WORK/tokenizer-eval.json" "$tdest/eval.json"
  ln -sfn "../../tokenizer/$NAME" "$dest/tokenizer"
  "$bin" eval --setup "$SETUP" --policy "$dest" --episodes "$SHIP_EPISODES" \
    --seed "$seed" --report "$dest/eval.json" >/dev/null
  log ship "$dest: $(python3 -c "import json; print(json.load(open('$dest/eval.json'))['task']['success_rate'])")"
fi
