#!/usr/bin/env bash
# Model v2's per-change ablation (issue 11; results in models/MODEL_CARD.md, "Training ablations").
#
#   bash tools/v2_ablation.sh ARM [ARM ...]   # ARM: full | no_source_context | absolute_root | no_data_changes
#
# Every arm trains the same budget from the same start: the step-7868 weights (model v1, the start model v2
# itself warm-started from; read out of git at commit 39e6121), models/configs/v2.json with one change taken
# out (the control: all of its data changes), STEPS steps (default 2500) at batch 64 with the learning rate's
# cosine run over those steps, seed 0.
# Then the arm is exported and measured by `python -m models.eval` (RUNS x CASES, default 4 x 64, the same
# cases and seeds for every arm) into docs/eval/ablation_v2_<ARM>.json.
#   full               models/configs/v2.json as is
#   no_source_context  triplets' source_context_prob 0: every training context is the edited motion's own
#                      frames (the context leak the review found)
#   absolute_root      models/data/normalizer.json: the pelvis's ground channels absolute (model v1's), not
#                      per-frame velocities
#   no_data_changes    the control: absolute root and none of v2's triplet augmentations (source context, speed,
#                      mirroring); what is left of v2 is its part head, coordinator schedule and the sampler's
#                      root_guidance 0, so this is "more step-7868 training" at the same budget
# Training runs on one torch thread pinned to CPU $CORE (default 1), so the main training keeps the other core.
# Work files go to $WORK (default /tmp/motionrefit_ablation): checkpoints, exported weights, logs.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PY:-.venv/bin/python}
STEPS=${STEPS:-2500}
RUNS=${RUNS:-4}
CASES=${CASES:-64}
CORE=${CORE:-1}
WORK=${WORK:-/tmp/motionrefit_ablation}
START_COMMIT=39e6121          # "Shipped weights retrained (step 7,868 ...)": model v1
export OMP_NUM_THREADS=1 MKL_NUM_THREADS=1 PYTHONUNBUFFERED=1
[ $# -gt 0 ] || { sed -n 2,20p "$0"; exit 2; }

mkdir -p "$WORK"
v1="$WORK/weights_step7868"
if [ ! -f "$v1/manifest.json" ]; then
  mkdir -p "$v1"
  for f in $(git ls-tree --name-only "$START_COMMIT" motionrefit_addon/weights/); do
    git show "$START_COMMIT:$f" > "$v1/$(basename "$f")"
  done
fi

for arm in "$@"; do
  case "$arm" in
    full)              sets=() ;;
    no_source_context) sets=(--set 'data.triplets={"source_context_prob": 0.0, "speed_prob": 0.5, "mirror_prob": 0.5}') ;;
    absolute_root)     sets=(--set data.normalizer=models/data/normalizer.json) ;;
    no_data_changes)   sets=(--set data.normalizer=models/data/normalizer.json
                             --set 'data.triplets={"source_context_prob": 0.0, "speed_prob": 0.0, "mirror_prob": 0.0}') ;;
    *) echo "unknown arm $arm (full | no_source_context | absolute_root | no_data_changes)" >&2; exit 2 ;;
  esac
  ck="$WORK/$arm"
  echo "== $(date -u +%FT%TZ) $arm: training $STEPS steps -> $ck (log $ck.log)"
  taskset -c "$CORE" nice -n 5 "$PY" -m models.train --config models/configs/v2.json --out "$ck" --resume \
    --init-weights "$v1" --set train.max_steps="$STEPS" --set train.seed=0 "${sets[@]}" > "$ck.log" 2>&1
  weights="$WORK/weights_$arm"
  rm -rf "$weights" && cp -r motionrefit_addon/weights "$weights"
  echo "== $(date -u +%FT%TZ) $arm: export -> $weights"
  taskset -c "$CORE" "$PY" -m exporter all --checkpoints "$ck" --out "$weights" > "$ck.export.log" 2>&1
  mkdir -p "$WORK/eval_$arm"
  echo "== $(date -u +%FT%TZ) $arm: evaluation ($RUNS x $CASES)"
  taskset -c "$CORE" "$PY" -m models.eval --weights "$weights" --runs "$RUNS" --cases "$CASES" --threads 1 \
    --coordinator-strength 0 --label "v2 ablation: $arm, $STEPS steps from step-7868" \
    --out "$WORK/eval_$arm/results.md" > "$ck.eval.log" 2>&1
  cp "$WORK/eval_$arm/results.json" "docs/eval/ablation_v2_$arm.json"
  echo "== $(date -u +%FT%TZ) $arm: done -> docs/eval/ablation_v2_$arm.json"
done
