#!/usr/bin/env bash
# One GPU lease, spent in a few self-contained device commands: `bash scripts/gpu_runbook.sh STAGE`.
#
#   smoke    versions, a /tmp persistence check, and every stage below on `tiny` (seconds each)
#   train1   `small` data (MJX, stored flat; timed against the C engine too), the planner's models
#            (video, vlm) and the executing goal policy, exported, the planner benchmark on them
#   train2   the same data (reused from SCRATCH when /tmp persisted, else regenerated), the other
#            models (inverse, unipi, lang_policy, lang_policy_short), exported
#   bench    environment benchmark (MJX vs C engine at batch 1/256/4096), planner benchmark with
#            stand-in models (the paper's Table 1 setting and a sweep, reference at equal horizon),
#            expert success over 200 MJX episodes per task
#   tables   the four tables at the paper's execution budget on the trained bundle in SCRATCH
#            (only where /tmp persisted from train1/train2: the bundle is too big to carry)
#   cpu1     the `cpu` networks unchanged (the shipped bundle's sizes, so it still plans on a CPU):
#            `cpu` data on the card's host cores (C engine, flat), then the video model in one
#            process and goal_policy, inverse, vlm / lang_policy, lang_policy_short in two others
#            sharing the card, each trained for the steps its measured rate fits in CPU_TRAIN_S;
#            eval.train_report with the shipped judge; the bf16 export, in pieces
#   cpu2     the same for UniPi
#   cpu3     the execution, extraction and video-accuracy tables at the `cpu` search budget and
#            the paper's episode counts (50 per task per method) on a carried bundle (CPU_BUNDLE)
#   video_ablate  issue 23's recipe ablation at equal wall time: `cpu` data (as cpu1), then the
#            video model under each of VIDEO_VARIANTS ("name:overrides;..."), all sharing the card
#            for ABL_TRAIN_S each, then eval.video_curve on each run (OUT/curve_<name>.json);
#            set SCRATCH afresh for new data (a persisted /tmp keeps the last data set)
#   collect  (here, not on the device) rejoin the bundle pieces and copy the JSONs to results/gpu
#
# Each stage writes what it measures under OUT as soon as it is measured (JSON stamped with card,
# command, commit and wall time by scripts/gpu_stamp.py; the log is tee'd to OUT/<stage>.log) and
# stops starting new steps once BUDGET seconds have passed, so a command ends inside 10 minutes.
# Bundles come back as .tgz pieces of at most 15 MB. The wheels are installed by the device
# command itself (README, "GPU runbook"); the tests run every stage on `tiny` with CPU jax.
set -uo pipefail
cd "$(dirname "$0")/.."
STAGE=${1:?usage: gpu_runbook.sh smoke|train1|train2|bench|tables|cpu1|cpu2|cpu3|collect}
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD${PYTHONPATH:+:$PYTHONPATH}
PY=${PY:-python3}
RUN=${RUN:-$PY}                  # runs the `-m` modules (tests: the import tracer)
OUT=${OUT:-results/gpu_run}
SCRATCH=${SCRATCH:-/tmp/vlp}     # data, workdirs and bundle; kept only if /tmp outlives a command
BUDGET=${BUDGET:-510}            # seconds after which no new step starts
SIZE=${SIZE:-small}
GEN_BACKEND=${GEN_BACKEND:-mjx}
GEN_C=${GEN_C:-1}                # also time the generation on the C engine
EXPERT_BACKEND=${EXPERT_BACKEND:-mjx}
TABLE_BACKEND=${TABLE_BACKEND:-mjx}
SMOKE_MODELS=${SMOKE_MODELS:-"video vlm goal_policy"}  # physics of the training set (the tests: cpu, MJX compiles slowly there)
COMMIT=$(cat .whl1/COMMIT 2>/dev/null || git rev-parse --short HEAD 2>/dev/null || echo unknown)  # the device copy's git may lag
T0=$(date +%s)
mkdir -p "$OUT" "$SCRATCH"
OUT=$(cd "$OUT" && pwd)
if [ "$STAGE" != collect ]; then exec > >(tee -a "$OUT/$STAGE.log") 2>&1; fi

log() { echo "[$(date +%H:%M:%S) +$(($(date +%s) - T0))s] $*"; }
left() { echo $((BUDGET - ($(date +%s) - T0))); }
# stamp JSON NAME CMD: adds card, command, commit and wall time (of the last step) to JSON.
stamp() {
  [ -f "$1" ] && $PY scripts/gpu_stamp.py "$1" --stage "$STAGE/$2" --command "$3" \
    --commit "$COMMIT" --wall "$WALL" --rc "$RC" || true
}
# step NAME JSON LIMIT CMD...: runs CMD under `timeout LIMIT` (capped by the budget left) unless the
# budget is spent; sets WALL and RC, and stamps JSON if CMD wrote it.
step() {
  local name=$1 json=$2 limit=$3 t s; shift 3
  t=$(left); WALL=0; RC=skipped
  if [ "$t" -lt 20 ]; then log "skip $name: budget spent"; return 0; fi
  [ "$limit" -gt "$t" ] && limit=$t
  log "start $name (limit ${limit}s): $*"
  s=$(date +%s); RC=0
  timeout "$limit" "$@" || RC=$?
  WALL=$(($(date +%s) - s))
  log "end $name: rc $RC, $WALL s"
  [ -n "$json" ] && stamp "$json" "$name" "$*"
  return 0
}

# Dataset and training settings per size; smoke runs every stage on tiny with these small values.
if [ "$STAGE" = smoke ]; then SIZE=tiny; fi
if [ "$SIZE" = tiny ]; then
  GEN_ARGS=${GEN_ARGS:-"--episodes 4 --validation-episodes 2"}
  TRAIN_ARGS=${TRAIN_ARGS:-"--config.num_steps=2"}
  BENCH_ENV_ARGS=${BENCH_ENV_ARGS:-"--batches 1,4 --steps 2"}
  PLAN_ARGS=${PLAN_ARGS:-"--quick --repeats 1 --settings 1x2x2x2 --reference-max-horizon 2"}
  PLAN_BUNDLE_ARGS=${PLAN_BUNDLE_ARGS:-"--quick --repeats 1 --settings 1x2x2x1
    --reference-max-horizon 1"}
  EXPERT_ARGS=${EXPERT_ARGS:-"--episodes 2 --max-steps 10"}
  TABLE_ARGS=${TABLE_ARGS:-"--episodes 1 --num-envs 1 --budget-name smoke --execution max_steps=4
    frames_per_plan=2 calls_per_frame=1 text_steps=2 beams=1 text_branch=2 video_branch=1
    horizon=1 ddim_steps=2 --video-plans beams=1 text_branch=2 video_branch=1 horizon=1
    ddim_steps=2 --judge-steps 4 --methods expert vlp --tasks make_line --gifs 0"}
  LIMIT=${LIMIT:-240}
else
  GEN_ARGS=${GEN_ARGS:-}
  TRAIN_ARGS=${TRAIN_ARGS:-}
  BENCH_ENV_ARGS=${BENCH_ENV_ARGS:-"--batches 1,256,4096 --steps 10"}
  PLAN_ARGS=${PLAN_ARGS:-"--repeats 2 --reference-max-horizon 2
    --settings 2x4x4x16,2x4x4x2,1x1x1x16,1x4x4x16,4x4x4x16,2x8x8x16"}
  PLAN_BUNDLE_ARGS=${PLAN_BUNDLE_ARGS:-"--repeats 2 --reference-max-horizon 2
    --settings 2x4x4x2,2x4x4x16"}
  EXPERT_ARGS=${EXPERT_ARGS:-"--episodes 200"}
  # The paper's execution budget: H 2, B 2, branching 16 (A 4 x D 4), 16-frame clips, the policy
  # called 4 times per frame, 1500 steps.
  TABLE_ARGS=${TABLE_ARGS:-"--episodes 10 --num-envs 10 --gifs 0"}  # the paper's two settings
  LIMIT=${LIMIT:-480}
fi
DATA=$SCRATCH/data/$SIZE
WORK=$SCRATCH/work/$SIZE
BUNDLE=$SCRATCH/bundle/$SIZE

versions() {
  log "commit $COMMIT; stage $STAGE; size $SIZE; out $OUT; scratch $SCRATCH"
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader 2>/dev/null || true
  $PY - <<'EOF'
import importlib.metadata as md, platform
import jax
print("python", platform.python_version(), "| jax", jax.__version__, jax.devices())
for d in ("flax", "optax", "orbax-checkpoint", "mujoco", "mujoco-mjx", "ml_collections",
          "tensorboardX", "trimesh", "numpy"):
    try:
        print(f"  {d} {md.version(d)}")
    except md.PackageNotFoundError:
        print(f"  {d} MISSING")
EOF
}

persistence() {  # did /tmp outlive the last command? (logged, then renewed)
  local marker=$SCRATCH/persist.txt
  if [ -f "$marker" ]; then log "/tmp persisted: $(cat "$marker")"; else log "/tmp fresh"; fi
  echo "$STAGE at $(date -u +%FT%TZ) on $(hostname)" > "$marker"
}

data() {  # the training set, stored flat in SCRATCH; regenerated unless complete
  if [ -f "$DATA/COMPLETE.json" ]; then log "reusing $DATA"; return 0; fi
  step gen_mjx "" "$LIMIT" $RUN -m envs.generate --config "$SIZE" --backend "$GEN_BACKEND" --storage flat \
    --out "$DATA" --overwrite $GEN_ARGS
  cp "$DATA/generation.json" "$OUT/gen_mjx_$STAGE.json" 2>/dev/null &&
    stamp "$OUT/gen_mjx_$STAGE.json" gen_mjx "envs.generate --config $SIZE --backend mjx $GEN_ARGS"
}

data_c_engine() {  # the same generation on the machine's CPU cores, for the comparison
  step gen_c_engine "" "$LIMIT" $RUN -m envs.generate --config "$SIZE" --backend cpu \
    --storage flat --out "$SCRATCH/data_c/$SIZE" --overwrite $GEN_ARGS
  cp "$SCRATCH/data_c/$SIZE/generation.json" "$OUT/gen_c_engine.json" 2>/dev/null &&
    stamp "$OUT/gen_c_engine.json" gen_c_engine "envs.generate --config $SIZE --backend cpu $GEN_ARGS"
  rm -rf "$SCRATCH/data_c"
}

train() {  # train MODELS... in WORK/TAG, export them into BUNDLE, ship them in pieces
  local tag=$1 t0 summary; shift
  t0=$(date +%s)
  summary=$OUT/train_${SIZE}_$tag.json
  for model in "$@"; do
    step "train_$model" "" "$LIMIT" $RUN -m train --model "$model" --config "$SIZE" \
      --workdir "$WORK/$tag" --data "$DATA" $TRAIN_ARGS
    WALL=$(($(date +%s) - t0))
    cp "$WORK/$tag/train_summary.json" "$summary" 2>/dev/null &&
      stamp "$summary" "train_$tag" "train --config $SIZE --model $* $TRAIN_ARGS"
  done
  step export "" 120 $RUN -m train.export --workdir "$WORK/$tag" --out "$BUNDLE" --dtype bfloat16
  local have=() m
  for m in "$@"; do [ -d "$BUNDLE/$m" ] && have+=("$m"); done
  if [ ${#have[@]} -gt 0 ]; then
    tar czf "$SCRATCH/bundle_$tag.tgz" -C "$BUNDLE" "${have[@]}"
    split -b 15000000 -d -a 1 "$SCRATCH/bundle_$tag.tgz" "$OUT/bundle_${SIZE}_$tag.tgz.part"
    log "bundle ${have[*]}: $(du -sh "$SCRATCH/bundle_$tag.tgz" | cut -f1) in" \
      "$(ls "$OUT" | grep -c "bundle_${SIZE}_$tag") pieces"
    rm -f "$SCRATCH/bundle_$tag.tgz"
  fi
}

plan_bundle() {  # planner benchmark on the trained models, if both planner models exist
  if [ -d "$BUNDLE/video" ] && [ -d "$BUNDLE/vlm" ]; then
    step plan_bundle "$OUT/planner_bench_$SIZE.json" "$LIMIT" $RUN -m plan.bench --bundle "$BUNDLE" \
      --out "$OUT/planner_bench_$SIZE.json" $PLAN_BUNDLE_ARGS
  else
    log "no trained planner bundle in $BUNDLE: planner benchmark on it skipped"
  fi
}

bench() {
  step bench_env "$OUT/bench_env.json" "$LIMIT" $RUN -m envs.tabletop.bench --out "$OUT/bench_env.json" \
    $BENCH_ENV_ARGS
  step plan_stand_in "$OUT/planner_bench.json" "$LIMIT" $RUN -m plan.bench \
    --out "$OUT/planner_bench.json" $PLAN_ARGS
  step expert_mjx "$OUT/expert_mjx.json" "$LIMIT" $RUN -m envs.tabletop.measure_expert --backend "$EXPERT_BACKEND" \
    --out "$OUT/expert_mjx.json" $EXPERT_ARGS
}

tables() {
  if [ ! -d "$BUNDLE" ]; then log "no bundle at $BUNDLE (/tmp did not persist?): tables skipped"; return 0; fi
  step tables "" "$LIMIT" $RUN -m eval --workdir "$BUNDLE" --out "$OUT/tables" \
    --backend "$TABLE_BACKEND" $TABLE_ARGS
  for f in "$OUT"/tables/*.json; do stamp "$f" tables "eval --backend $TABLE_BACKEND $TABLE_ARGS"; done
}

# ---- the `cpu` networks, unchanged, trained on the card (stages cpu1, cpu2)
# Each model is trained by `fill`: a short probe run measures its training rate, then the real
# run gets the steps that fit its share of the budget (scripts/gpu_steps.py), so the cosine
# schedule completes. Models of one group train one after another in one process; groups share
# the card as separate processes (XLA_PYTHON_CLIENT_MEM_FRACTION).
CPU_CONFIG=${CPU_CONFIG:-cpu}                        # the tests run these stages on tiny
CPU_GEN_ARGS=${CPU_GEN_ARGS:-}                       # e.g. "--episodes 2000"
CPU_TRAIN_S=${CPU_TRAIN_S:-300}                      # seconds of training per group
CPU_VIDEO_BATCH=${CPU_VIDEO_BATCH:-256}
CPU_POLICY_BATCH=${CPU_POLICY_BATCH:-512}
CPU_VIDEO_ARGS=${CPU_VIDEO_ARGS:-"--config.lr=7e-4 --config.warmup_steps=200"}
CPU_POLICY_ARGS=${CPU_POLICY_ARGS:-"--config.lr=1e-3"}
CPU_PROBE_STEPS=${CPU_PROBE_STEPS:-40}
CPU_CURVE_POINTS=${CPU_CURVE_POINTS:-12}              # video checkpoints kept for its learning curve
CPU_CURVE_ARGS=${CPU_CURVE_ARGS:-"--clips 256"}
CPU_MIN_STEPS=${CPU_MIN_STEPS:-50}                    # the fewest steps a model trains
CPU_REPORT_ARGS=${CPU_REPORT_ARGS:-"--probe results/judge.npz"}
CPU_BUNDLE=${CPU_BUNDLE:-bundles/cpu}                 # cpu3: a tracked (carried) bundle
CPU_TABLE_ARGS=${CPU_TABLE_ARGS:-"--episodes 50 --num-envs 50 --gifs 0
  --tables execution extraction video_accuracy"}

fill() {  # MODEL SECONDS BATCH ARGS...: probe, then train MODEL to fill SECONDS
  local model=$1 seconds=$2 batch=$3 t0 steps probe=$SCRATCH/probe/${TAG:-}$1 small; shift 3
  t0=$(date +%s)
  rm -rf "$probe"
  small="--config.eval.num_examples=64"  # the probe's one evaluation, kept short
  case $model in video|unipi) small="$small --config.eval.num_clips=4";; esac
  # A read-then-act policy trains its reader first (model.reader_steps): the probe times the head.
  if $PY -c "import sys; from train import configs; sys.exit(configs.get_config('$model', \
      '$CPU_CONFIG').model.get('arch') != 'reader')" 2>/dev/null; then
    small="$small --config.model.reader_steps=2"
  fi
  $RUN -m train --model "$model" --config "$CPU_CONFIG" --workdir "$probe" --data "$DATA" "$@" $small \
    --config.num_steps="$CPU_PROBE_STEPS" --config.log_every=10 --config.eval_every=100000 \
    --config.ckpt_every=100000 > "$OUT/probe_${TAG:-}$model.log" 2>&1 || true
  steps=$($PY scripts/gpu_steps.py "$probe/$model" $((seconds - ($(date +%s) - t0) - 30)) "$batch" \
    --min "$CPU_MIN_STEPS")
  log "train $model: $steps steps of $batch (probe $(($(date +%s) - t0)) s)"
  local every=$steps
  # The video models keep CPU_CURVE_POINTS checkpoints for eval.video_curve (issue 23).
  case $model in video|unipi) [ "$CPU_CURVE_POINTS" -gt 0 ] &&
    every=$(( (steps + CPU_CURVE_POINTS - 1) / CPU_CURVE_POINTS ));; esac
  timeout $((seconds + 120)) $RUN -m train --model "$model" --config "$CPU_CONFIG" --workdir "$WORK" \
    --data "$DATA" "$@" --config.num_steps="$steps" --config.ckpt_every="$every" \
    --config.keep_checkpoints=1000 --config.eval_every="$steps" > "$OUT/train_${TAG:-}$model.log" 2>&1
  log "end $model: rc $?, $(($(date +%s) - t0)) s"
}

group() {  # SECONDS FRACTION MODEL...: train the models one after another in SECONDS
  local seconds=$1 frac=$2 each; shift 2
  [ $# -gt 0 ] || return 0
  each=$((seconds / $#))
  for m in "$@"; do
    if [ "$m" = video ] || [ "$m" = unipi ]; then
      XLA_PYTHON_CLIENT_MEM_FRACTION=$frac fill "$m" "$each" "$CPU_VIDEO_BATCH" \
        --config.batch_size="$CPU_VIDEO_BATCH" $CPU_VIDEO_ARGS
    else
      XLA_PYTHON_CLIENT_MEM_FRACTION=$frac fill "$m" "$each" "$CPU_POLICY_BATCH" \
        --config.batch_size="$CPU_POLICY_BATCH" $CPU_POLICY_ARGS
    fi
  done
}

cpu_stage() {  # TAG GROUP1 -- GROUP2 -- GROUP3: data, three groups side by side, report, bundle
  local tag=$1 g1=() g2=() g3=() which=1 t0; shift
  for a in "$@"; do
    if [ "$a" = -- ]; then which=$((which + 1)); continue; fi
    case $which in 1) g1+=("$a");; 2) g2+=("$a");; *) g3+=("$a");; esac
  done
  SIZE=$CPU_CONFIG; DATA=$SCRATCH/data/$CPU_CONFIG; WORK=$SCRATCH/work/cpu_$tag
  BUNDLE=$SCRATCH/bundle/cpu_$tag
  rm -rf "$WORK" "$BUNDLE"
  export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$SCRATCH/jax_cache} \
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-0}
  if [ ! -f "$DATA/COMPLETE.json" ]; then
    # The C engine on the card's host cores: the same physics as the CPU-trained bundle's data.
    step gen_cpu "" "$LIMIT" $RUN -m envs.generate --config "$CPU_CONFIG" --backend cpu --storage flat \
      --out "$DATA" --overwrite $CPU_GEN_ARGS
    cp "$DATA/generation.json" "$OUT/gen_cpu_$tag.json" 2>/dev/null &&
      stamp "$OUT/gen_cpu_$tag.json" gen_cpu \
        "envs.generate --config $CPU_CONFIG --backend cpu $CPU_GEN_ARGS"
  fi
  t0=$(date +%s)
  local pids=()
  group "$CPU_TRAIN_S" 0.45 "${g1[@]}" & pids+=($!)
  group "$CPU_TRAIN_S" 0.2 "${g2[@]}" & pids+=($!)
  group "$CPU_TRAIN_S" 0.2 "${g3[@]}" & pids+=($!)
  wait "${pids[@]}"  # not a bare wait: that would wait for the log's tee too
  WALL=$(($(date +%s) - t0)); RC=0
  cp "$WORK/train_summary.json" "$OUT/train_cpu_gpu_$tag.json" 2>/dev/null &&
    stamp "$OUT/train_cpu_gpu_$tag.json" "train_cpu_$tag" \
      "train --config $CPU_CONFIG (gpu_runbook.sh cpu$tag)"
  for m in video unipi; do
    [ -d "$WORK/$m" ] && [ "$CPU_CURVE_POINTS" -gt 0 ] &&
      step "curve_$m" "$OUT/${m}_curve_gpu_$tag.json" 150 $RUN -m eval.video_curve \
        --workdir "$WORK" --model "$m" --out "$OUT/${m}_curve_gpu_$tag" $CPU_CURVE_ARGS
  done
  step report "$OUT/train_report_cpu_gpu_$tag.json" 150 $RUN -m eval.train_report \
    --workdir "$WORK" --out "$OUT/train_report_cpu_gpu_$tag.json" $CPU_REPORT_ARGS
  step export "" 120 $RUN -m train.export --workdir "$WORK" --out "$BUNDLE" --dtype bfloat16
  if [ -d "$BUNDLE" ]; then
    tar czf "$SCRATCH/bundle_cpu_$tag.tgz" -C "$BUNDLE" .
    split -b 15000000 -d -a 1 "$SCRATCH/bundle_cpu_$tag.tgz" "$OUT/bundle_cpu_gpu_$tag.tgz.part"
    rm -f "$SCRATCH/bundle_cpu_$tag.tgz"
  fi
  # At most 8 files come back: the probes' and the trainings' logs are folded into one.
  cat "$OUT"/probe_*.log "$OUT"/train_*.log > "$SCRATCH/train_logs.log" 2>/dev/null &&
    rm -f "$OUT"/probe_*.log "$OUT"/train_*.log &&
    tail -c 6000000 "$SCRATCH/train_logs.log" > "$OUT/train_logs_$tag.log"
}

# name:args; the args may name another config file (`--config FILE`, the last --config wins).
# The first round (2026-12-20: guidance 1 as shipped, min-SNR 5, 2x2 patches, on 1000 and 5000
# episodes) is results/gpu/video_ablate.md; this default is the next one, the moving-pixel weight.
VIDEO_VARIANTS=${VIDEO_VARIANTS:-"base:--config.model.guidance=1.0;\
moving9:--config configs/variant_video_moving_cpu.py;\
moving3:--config configs/variant_video_moving_cpu.py --config.model.moving_weight=3.0"}
ABL_TRAIN_S=${ABL_TRAIN_S:-330}
ABL_CURVE_POINTS=${ABL_CURVE_POINTS:-6}

video_ablate() {  # the video model under each of VIDEO_VARIANTS, side by side on the card
  local pids=() v name args frac
  SIZE=$CPU_CONFIG; DATA=$SCRATCH/data/$CPU_CONFIG
  export JAX_COMPILATION_CACHE_DIR=${JAX_COMPILATION_CACHE_DIR:-$SCRATCH/jax_cache} \
    JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=${JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS:-0}
  if [ ! -f "$DATA/COMPLETE.json" ]; then
    step gen_cpu "" "$LIMIT" $RUN -m envs.generate --config "$CPU_CONFIG" --backend cpu --storage flat \
      --out "$DATA" --overwrite $CPU_GEN_ARGS
  fi
  IFS=';' read -ra variants <<< "$VIDEO_VARIANTS"
  frac=$(awk "BEGIN {print 0.9 / ${#variants[@]}}")
  for v in "${variants[@]}"; do
    name=${v%%:*}; args=${v#*:}
    (
      WORK=$SCRATCH/work/abl_$name; TAG=${name}_; rm -rf "$WORK"
      CPU_CURVE_POINTS=$ABL_CURVE_POINTS
      # shellcheck disable=SC2086
      XLA_PYTHON_CLIENT_MEM_FRACTION=$frac fill video "$ABL_TRAIN_S" "$CPU_VIDEO_BATCH" \
        --config.batch_size="$CPU_VIDEO_BATCH" $CPU_VIDEO_ARGS $args
      mv "$OUT/probe_${TAG}video.log" "$SCRATCH/probe_$name.log" 2>/dev/null
      mv "$OUT/train_${TAG}video.log" "$SCRATCH/train_$name.log" 2>/dev/null
      XLA_PYTHON_CLIENT_MEM_FRACTION=$frac step "curve_$name" "$OUT/curve_$name.json" 200 \
        $RUN -m eval.video_curve --workdir "$WORK" --model video --out "$SCRATCH/curve_$name" \
        $CPU_CURVE_ARGS
      cp "$SCRATCH/curve_$name.json" "$OUT/curve_$name.json" 2>/dev/null &&
        stamp "$OUT/curve_$name.json" "curve_$name" "train --model video --config $CPU_CONFIG $args"
    ) &
    pids+=($!)
    sleep 2
  done
  wait "${pids[@]}"
  cat "$SCRATCH"/probe_*.log "$SCRATCH"/train_*.log 2>/dev/null | tail -c 6000000 > "$OUT/train_logs_abl.log"
}

case $STAGE in
  smoke)
    versions; persistence
    step imports "" 120 $PY -c "import importlib, sys
for m in ('envs.tabletop.bench', 'envs.generate', 'envs.tabletop.measure_expert', 'train.__main__', 'train.export',
          'plan.bench', 'eval.__main__', 'eval.tabletop'):
    importlib.import_module(m)
bad = [m for m in ('tensorflow_datasets', 'brax', 'array_record') if m in sys.modules]
assert not bad, bad
print('imports ok')"
    rm -rf "$DATA" "$WORK" "$BUNDLE"
    data; [ "$GEN_C" = 1 ] && data_c_engine
    train 1 $SMOKE_MODELS
    plan_bundle
    bench
    tables
    rm -rf "$DATA" "$WORK" "$BUNDLE" ;;
  train1)
    versions; persistence
    data; data_c_engine
    train 1 video vlm goal_policy
    plan_bundle ;;
  train2)
    versions; persistence
    data
    train 2 inverse unipi lang_policy lang_policy_short ;;
  bench)
    versions; persistence; bench ;;
  tables)
    versions; persistence; tables ;;
  cpu1)
    versions; persistence
    cpu_stage 1 ${CPU1_GROUPS:-video -- goal_policy inverse vlm -- lang_policy lang_policy_short} ;;
  video_ablate)
    versions; persistence; video_ablate ;;
  cpu2)
    versions; persistence
    cpu_stage 2 unipi -- -- ;;
  cpu3)  # the tables at the `cpu` search budget, the paper's episode counts, on a carried bundle
    versions; persistence
    step tables "" "$LIMIT" $RUN -m eval --config "$CPU_CONFIG" --workdir "$CPU_BUNDLE" \
      --out "$OUT/tables" --judge results/judge.npz $CPU_TABLE_ARGS
    for f in "$OUT"/tables/*.json; do
      stamp "$f" tables "eval --config $CPU_CONFIG --workdir $CPU_BUNDLE $CPU_TABLE_ARGS"
    done ;;
  collect)  # FILES: folders holding what the device commands returned
    mkdir -p results/gpu bundles/small
    for d in ${FILES:?set FILES to the returned folders}; do
      cp "$d"/*.json "$d"/*.log results/gpu/ 2>/dev/null || true
      for tag in 1 2; do
        if ls "$d"/bundle_small_$tag.tgz.part* >/dev/null 2>&1; then
          cat "$d"/bundle_small_$tag.tgz.part* | tar xzf - -C bundles/small
        fi
      done
      [ -d "$d/tables" ] && cp -r "$d/tables" results/gpu/
    done
    ls -la results/gpu bundles/small ;;
  *) echo "unknown stage $STAGE"; exit 2 ;;
esac
log "stage $STAGE done in $(($(date +%s) - T0)) s"
ls -la "$OUT" | tail -n +2
