#!/usr/bin/env bash
# Every README figure that depends on the network's weights, for one checkpoint, into one folder.
#
#   scripts/measure_checkpoint.sh CKPT OUT
#
# CKPT: a model.safetensors (or a checkpoint folder, or a trainer step-*.pt). OUT: a new folder.
# Runs two lanes at once, one core and one torch thread each (the README's figures are measured
# that way), and writes OUT/<job>/ and OUT/<job>.log per job, then OUT/summary.txt with the
# lines each job prints as its result. About 15 min on the project's 2-core machine when idle.
#
# Needs the worlds of the README (runs/photos128 for the held-out people and the reconstruction
# table; `vfa synth` recipes in checkpoints/photos-r1/README.md) and, for the real-video strips,
# ../shared/data/faces/videos (jobs whose data is missing are skipped and say so).
# Knobs: LANES="0 1" (cores), VIDEOS (folder of the real RGB videos), JOBS (subset, e.g. "heldout demo"),
# PHOTOS (the held-out split: a photo world's photos.json, e.g. checkpoints/photos-r1/photos.json),
# REAL (prepared real videos held out of training, default runs/real128t: checkpoints/real-joint-r18/README.md).
#
# The picture and strip jobs write docs-ready files into OUT (not into docs/): copy what you keep.
set -uo pipefail
if [ $# -ne 2 ]; then echo "usage: $0 CKPT OUT" >&2; exit 2; fi
CKPT=$1; OUT=$2
if [ ! -e "$CKPT" ]; then echo "$0: $CKPT: no such checkpoint" >&2; exit 2; fi
if [ -e "$OUT" ]; then echo "$0: $OUT exists; give a new folder" >&2; exit 2; fi
cd "$(dirname "$0")/.."
mkdir -p "$OUT" || exit 2
read -r -a LANE <<< "${LANES:-0 1}"
VIDEOS=${VIDEOS:-../shared/data/faces/videos}
PHOTOS=${PHOTOS:-runs/photos128/photos.json}
REAL=${REAL:-runs/real128t}
JOBS=${JOBS:-"heldout heldout_headnet retarget_a retarget_b surface surface_paper evaluate latent demo demo_stylised real real_motion"}
export OMP_NUM_THREADS=1

job() {  # job NAME CMD...: one job on the lane's core, its output into OUT/NAME.log
  local name=$1; shift
  echo "== $name $(date +%T)"
  taskset -c "$CORE" "$@" > "$OUT/$name.log" 2>&1
  echo "rc $? $name $(date +%T)"
}

run_job() {
  case $1 in
    heldout|heldout_headnet)
      [ -f $PHOTOS ] || { echo "skip $1: no $PHOTOS"; return; }
      local extra=(); [ "$1" = heldout_headnet ] && extra=(--head network)
      job "$1" python benchmarks/heldout_people.py --checkpoint "$CKPT" --photos-json $PHOTOS --views crop \
        --out "$OUT/$1" "${extra[@]}" ;;
    retarget_a) job "$1" python -m vfa.evaluation.retarget_eval --out "$OUT/$1" --checkpoint "$CKPT" \
        --skip-oracle --kinds same_topology remeshed ;;
    retarget_b) job "$1" python -m vfa.evaluation.retarget_eval --out "$OUT/$1" --checkpoint "$CKPT" \
        --skip-oracle --kinds dense stylised ;;
    surface) job "$1" python benchmarks/surface_quality.py --frames 300 --checkpoint "$CKPT" --out "$OUT/$1" ;;
    surface_paper) job "$1" python benchmarks/surface_quality.py --frames 300 --methods network \
        --checkpoint "$CKPT" --out "$OUT/$1" --set head=network --set smooth_frames=0 --rt head=null \
        --rt rigid_parts=false --rt smooth_vertices=null --rt dead_band_rel=null ;;
    evaluate)
      [ -d runs/photos128/test ] || { echo "skip $1: no runs/photos128/test"; return; }
      job "$1" vfa evaluate --data runs/photos128 --split test --frame-step 2 --out "$OUT/$1" \
        --checkpoint "$CKPT" --name measured ;;
    latent) job "$1" python benchmarks/motion_latent.py "$CKPT" ;;
    real_motion)
      [ -d $REAL ] || { echo "skip $1: no $REAL"; return; }
      job "$1" python benchmarks/real_video_motion.py "$CKPT" --data $REAL --every 2 --threads 1 ;;
    demo) job "$1" vfa demo --out "$OUT/$1" --checkpoint "$CKPT" --threads 1 \
        && taskset -c "$CORE" python benchmarks/demo_roughness.py "$OUT/$1" >> "$OUT/$1.log" 2>&1 \
        && python scripts/frame_strip.py "$OUT/$1/preview.mp4" "$OUT/demo_strip.png" --frames 0 20 40 50 59 \
             --scale 0.75 >> "$OUT/$1.log" 2>&1 ;;
    demo_stylised) job "$1" vfa demo --stylised --out "$OUT/$1" --checkpoint "$CKPT" --threads 1 \
        && python scripts/frame_strip.py "$OUT/$1/preview.mp4" "$OUT/demo_strip_stylised.png" \
             --frames 0 20 40 50 59 --scale 0.75 >> "$OUT/$1.log" 2>&1 ;;
    real)
      local v=$VIDEOS/KwaiVGI__LivePortrait__assets_examples_driving
      [ -f ${v}_d18.mp4 ] || { echo "skip $1: no ${v}_d18.mp4"; return; }
      job real_d18 vfa animate --avatar src/vfa/assets/demo/avatar.obj --driving ${v}_d18.mp4 \
        --out "$OUT/real_d18" --checkpoint "$CKPT" --max-frames 150 --threads 1
      for d in d0 d3 d6; do
        job real_$d vfa animate --avatar src/vfa/assets/demo/avatar.obj --driving ${v}_$d.mp4 \
          --out "$OUT/real_$d" --checkpoint "$CKPT" --threads 1
      done
      python scripts/frame_strip.py "$OUT/real_d18/preview.mp4" "$OUT/real_video_strip.png" \
        --frames 0 40 80 110 140 --scale 0.5
      python scripts/frame_strip.py "$OUT"/real_d{0,3,6}/preview.mp4 "$OUT/real_videos_strip.png" \
        --at 0 0.333 0.667 1 --scale 0.5 ;;
    *) echo "unknown job $1" ;;
  esac
}

# deal the jobs to the lanes in turn; each lane runs its share one after another
read -r -a ALL <<< "$JOBS"
pids=()
for i in "${!LANE[@]}"; do
  (
    CORE=${LANE[$i]}
    for j in $(seq "$i" "${#LANE[@]}" $((${#ALL[@]} - 1))); do run_job "${ALL[$j]}"; done
  ) > "$OUT/lane$i.log" 2>&1 &
  pids+=($!)
done
for p in "${pids[@]}"; do wait "$p"; done

{
  echo "checkpoint: $CKPT"
  for f in "$OUT"/heldout*/heldout.md; do [ -f "$f" ] && { echo "--- $f"; cat "$f"; }; done
  for f in "$OUT"/retarget_*/report.json; do [ -f "$f" ] && { echo "--- $f"; python scripts/retarget_table.py "$f"; }; done
  for f in "$OUT"/surface*.log; do [ -f "$f" ] && { echo "--- $f"; grep -E "^(oracle|landmarks|network) +\||teeth" "$f"; }; done
  [ -f "$OUT/evaluate/evaluation.md" ] && { echo "--- evaluate"; cat "$OUT/evaluate/evaluation.md"; }
  [ -f "$OUT/latent.log" ] && { echo "--- motion latent"; tail -12 "$OUT/latent.log"; }
  [ -f "$OUT/demo.log" ] && { echo "--- demo"; grep -E "roughness" "$OUT/demo.log"; }
  [ -f "$OUT/real_motion.log" ] && { echo "--- real videos"; grep -E "^\|" "$OUT/real_motion.log"; }
  grep -h "^rc [^0]" "$OUT"/lane*.log && echo "SOME JOBS FAILED (rc above)"
} > "$OUT/summary.txt" 2>&1
cat "$OUT/summary.txt"
! grep -qh "^rc [^0]" "$OUT"/lane*.log
