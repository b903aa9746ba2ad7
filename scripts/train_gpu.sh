#!/usr/bin/env bash
# One-shot training on one GPU: build a photo world with every CPU core, then train the
# generator and distil the dense flow in bf16 within a wall-clock budget, resuming from the
# bundled checkpoint. Everything goes into one folder:
#
#   scripts/train_gpu.sh OUT [PHOTOS_DIR]           # the real run (about 8 min of GPU training)
#   DRY_RUN=1 scripts/train_gpu.sh OUT [PHOTOS_DIR] # the same steps on CPU with a tiny config
#   VIDEOS=DIR scripts/train_gpu.sh OUT             # also real videos as training clips (vfa prepare)
#
# OUT/world      the synthetic world (vfa synth --photos PHOTOS_DIR --randomize, split by person)
# OUT/real       with VIDEOS: its videos as clips (depth estimated), one process per core;
#                VIDEOS_EXCLUDE: a grep -E pattern of videos to leave out (held-out people)
# OUT/runs       the two training runs (TensorBoard, checkpoints, log.jsonl)
# OUT/model      the final checkpoint (model.safetensors + config), what vfa animate --checkpoint takes
# OUT/summary.txt  the commands run and their timings
#
# Knobs (environment): PEOPLE, CLIPS, FRAMES, GEN_MINUTES, FLOW_MINUTES, BATCH, INIT, VIDEOS,
# VIDEOS_EXCLUDE, REAL_FRAMES, EXPRESSIVE (expressive events per second in the world's clips,
# default 2: expressions change within every clip), FLOW_EXPRESSION_WEIGHT (default 2). The two
# defaults are CPU round 5's recipe (checkpoints/expressive-r5/README.md). TRAIN_SET: more
# `vfa train --set` options for both stages, GEN_SET for the generator stage only, each
# space-separated (e.g. round 11's motion reader: INIT=checkpoints/motion-reader-r11/model.safetensors
# TRAIN_SET='overrides={"motion_reader":[32,64,96,128,128]}' GEN_SET=lambda_motion=5).
set -euo pipefail

OUT=${1:?usage: scripts/train_gpu.sh OUT [PHOTOS_DIR]}
PHOTOS=${2:-$(dirname "$0")/../../shared/data/faces/images}
NPROC=$(python -c 'import os; print(len(os.sched_getaffinity(0)))')  # not nproc: it obeys OMP_NUM_THREADS
INIT=${INIT:-$(python -c 'from vfa.pipeline import bundled_checkpoint; print(bundled_checkpoint() or "")')}

if [ -n "${DRY_RUN:-}" ]; then
  PEOPLE=${PEOPLE:-4}; CLIPS=${CLIPS:-1}; FRAMES=${FRAMES:-6}; SIZE=64; MODEL=tiny-64; INIT=""
  GEN_MINUTES=${GEN_MINUTES:-0.2}; FLOW_MINUTES=${FLOW_MINUTES:-0.1}; BATCH=${BATCH:-2}
  DEVICE=cpu; PRECISION=fp32; STEPS=20; WORKERS=0; VERTICES=2000; REAL_FRAMES=${REAL_FRAMES:-4}; MAX_VIDEOS=2
else
  PEOPLE=${PEOPLE:-400}; CLIPS=${CLIPS:-3}; FRAMES=${FRAMES:-48}; SIZE=128; MODEL=small-128
  GEN_MINUTES=${GEN_MINUTES:-6}; FLOW_MINUTES=${FLOW_MINUTES:-2}; BATCH=${BATCH:-32}
  DEVICE=cuda; PRECISION=bf16; STEPS=100000; WORKERS=$(( NPROC > 8 ? 8 : NPROC )); VERTICES=10000
  REAL_FRAMES=${REAL_FRAMES:-150}; MAX_VIDEOS=100000
fi
mkdir -p "$OUT"
log() { echo "$*" | tee -a "$OUT/summary.txt"; }
log "train_gpu.sh $(date -u +%FT%TZ): $NPROC cores, device $DEVICE, model $MODEL, init ${INIT:-none}"

# 1. the world, one vfa synth process per core (each writes every NPROC-th clip)
t0=$(date +%s)
synth=(vfa synth --out "$OUT/world" --photos "$PHOTOS" --randomize --people "$PEOPLE"
       --test-people $(( PEOPLE / 10 > 1 ? PEOPLE / 10 : 1 )) --clips-per-person "$CLIPS"
       --frames "$FRAMES" --size "$SIZE" --vertices "$VERTICES" --seed 0 --quiet
       --expressive-per-s "${EXPRESSIVE:-2}")
"${synth[@]}" --shard "0/$NPROC" > "$OUT/synth-0.log" 2>&1  # the first one writes photos.json
pids=()
for i in $(seq 1 $(( NPROC - 1 ))); do
  OMP_NUM_THREADS=1 "${synth[@]}" --shard "$i/$NPROC" > "$OUT/synth-$i.log" 2>&1 & pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done
log "world: ${synth[*]} (x$NPROC shards): $(( $(date +%s) - t0 )) s"

# 1b. real videos (optional) as training clips, one vfa prepare per core; a capture that fails is
#     named in prepare.log and left out
DATA=("$OUT/world")
if [ -n "${VIDEOS:-}" ]; then
  t0=$(date +%s)
  find "$VIDEOS" -maxdepth 1 -type f \( -iname '*.mp4' -o -iname '*.mov' -o -iname '*.avi' -o -iname '*.webm' \) \
    | grep -v -i -E "${VIDEOS_EXCLUDE:-^$}" | sort | head -n "$MAX_VIDEOS" > "$OUT/videos.txt"
  xargs -a "$OUT/videos.txt" -d '\n' -P "$NPROC" -I{} env OMP_NUM_THREADS=1 \
    vfa prepare {} --out "$OUT/real" --size "$SIZE" --stride 2 --max-frames "$REAL_FRAMES" \
    >> "$OUT/prepare.log" 2>&1 || true
  n_real=$(find "$OUT/real" -path '*/meta/*.json' 2>/dev/null | wc -l)
  log "real: $n_real of $(wc -l < "$OUT/videos.txt") videos from $VIDEOS prepared: $(( $(date +%s) - t0 )) s"
  [ "$n_real" -gt 0 ] && DATA+=("$OUT/real")
fi

# 2. the generator, flow-supervised and depth-weighted, within its budget
common=(--data "${DATA[@]}" --out "$OUT/runs" --model "$MODEL" --batch-size "$BATCH"
        --precision "$PRECISION" --device "$DEVICE" --workers "$WORKERS" --steps "$STEPS"
        --set lambda_flow=10 --set flow_expression_weight="${FLOW_EXPRESSION_WEIGHT:-2}" --set ckpt_every=500)
for kv in ${TRAIN_SET:-}; do common+=(--set "$kv"); done
t0=$(date +%s)
gen_init=(); [ -n "$INIT" ] && gen_init=(--init "$INIT")
for kv in ${GEN_SET:-}; do gen_init+=(--set "$kv"); done
vfa train "${common[@]}" "${gen_init[@]}" --lr 5e-4 --set rec_depth_weight=8 \
  --set max_minutes="$GEN_MINUTES" --set desc=gpu-generator
GEN_RUN=$(ls -d "$OUT"/runs/*gpu-generator | tail -n 1)
log "generator: $GEN_RUN, $(( $(date +%s) - t0 )) s"

# 3. the dense flow generator distilled from it
t0=$(date +%s)
vfa train "${common[@]}" --stage flow --init "$GEN_RUN/model.safetensors" --lr 1e-3 \
  --set max_minutes="$FLOW_MINUTES" --set desc=gpu-flow
FLOW_RUN=$(ls -d "$OUT"/runs/*gpu-flow | tail -n 1)
log "flow: $FLOW_RUN, $(( $(date +%s) - t0 )) s"

# 4. the checkpoint vfa animate takes
rm -rf "$OUT/model"
python - "$FLOW_RUN/model.safetensors" "$OUT/model" <<'EOF'
import sys
from vfa.animation.persist import load_model, save_model

save_model(load_model(sys.argv[1]), sys.argv[2])
EOF
log "model: $OUT/model (vfa animate --checkpoint $OUT/model)"
