#!/usr/bin/env bash
# docs/RESULTS.md from nothing: for each seed, train the main job and the same without the
# consistency loss (a run whose train.json exists is kept), export each best checkpoint (an
# existing artifact is kept), then run the ablation over all seeds. Usage (repo root):
#   bash bench/results.sh                      # SEEDS="42 43 44", about 1.5 h of training + the ablation
#   SEEDS="42 43" RESULTS=/tmp/RESULTS.md bash bench/results.sh
# Environment: SEEDS, RUNS (training runs), ART (artifacts), OUT (ablation json, per-set summaries),
# RESULTS (the markdown), SCENES (val scenes of the ablation), FRAME_STEP, PY; TRAIN_OVERRIDES,
# EXPORT_OVERRIDES, ABLATION_OVERRIDES: extra Hydra overrides of each step (space-separated).
set -euo pipefail
PY=${PY:-.venv/bin/python}
SEEDS=${SEEDS:-"42 43 44"}
RUNS=${RUNS:-logs/train/runs/results}
ART=${ART:-artifacts/results}
OUT=${OUT:-logs/results}
RESULTS=${RESULTS:-docs/RESULTS.md}
SCENES=${SCENES:-"[scene0024_00,scene0025_00,scene0026_00]"}
FRAME_STEP=${FRAME_STEP:-4}

declare -A TRAIN_ARGS=([main]="" [no_consistency]="loss=no_consistency")
for seed in $SEEDS; do
  for kind in main no_consistency; do
    run="$RUNS/${kind}_s$seed"
    if [ ! -f "$run/train.json" ]; then
      # shellcheck disable=SC2086
      $PY train.py seed="$seed" logger=csv ${TRAIN_ARGS[$kind]} hydra.run.dir="$run" ${TRAIN_OVERRIDES:-}
    fi
    if [ ! -f "$ART/${kind}_s$seed/format.json" ]; then
      best=$($PY -c "import json, pathlib, sys; print(pathlib.Path(json.load(open(sys.argv[1]))['best_checkpoint']).name)" "$run/train.json")
      # shellcheck disable=SC2086
      $PY -m export ckpt="$run/checkpoints/$best" out_dir="$ART/${kind}_s$seed" \
        hydra.run.dir="$OUT/export/${kind}_s$seed" ${EXPORT_OVERRIDES:-}
    fi
  done
done

note=$($PY - "$RUNS" $SEEDS <<'EOF'
import json, sys
runs, seeds = sys.argv[1], sys.argv[2:]
def val(kind):
    got = [json.load(open(f"{runs}/{kind}_s{s}/train.json")) for s in seeds]
    return ", ".join(f"{100 * g['value']:.1f}" for g in got)
print(f"Models: per seed ({', '.join(seeds)}) the main job (python train.py seed=S; best val mIoU "
      f"{val('main')} %) and the same without the consistency loss (loss=no_consistency; {val('no_consistency')} %), "
      "each exported from its best checkpoint with python -m export. Written by bash bench/results.sh; "
      "why the claims that fail here fail (measured): docs/ONLINE.md, The paper's ablations on our networks.")
EOF
)
note=${note//\'/\\\'}  # a quote inside Hydra's quoted value is escaped
seed_list="[$(echo $SEEDS | tr ' ' ',')]"
# shellcheck disable=SC2086
$PY eval.py --config-name online mode=ablation threads=1 \
  "artifact=$ART/main_s\${seed}" "online.ablation.no_consistency.artifact=$ART/no_consistency_s\${seed}" \
  "online.ablation.seeds=$seed_list" "online.ablation.scenes=$SCENES" "online.ablation.frame_step=$FRAME_STEP" \
  online.outputs.progress=false "out_dir=$OUT/ablation" "online.ablation.results=$RESULTS" \
  "online.ablation.note='$note'" "hydra.run.dir=$OUT/hydra" ${ABLATION_OVERRIDES:-}
