#!/usr/bin/env bash
# One device run: correctness (CUDA vs CPU, both rasterisers), per-kernel profile, block_dim and
# rasteriser A/B, the Table I bench (CPU + GPU in one run), sweeps, and the daemon benchmark
# (4 cameras 480x270 replayed through the whole pipeline). Usage: scripts/gpu_session.sh OUTDIR [REC]
set -uo pipefail
OUT=${1:?out dir}; REC=${2:-}
export PYTHONUNBUFFERED=1
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm,temperature.gpu --format=csv | tee $OUT/card.txt
python3 scripts/gpu_check.py --out $OUT 2>&1 | grep -v "^Module\|took\|^Warp\|CUDA Toolkit\|Devices:\|\"c\|Kernel cache\|cache/warp" | tee $OUT/gpu_check.log
RASTER=$(python3 -c "import json; d=json.load(open('$OUT/gpu_check.json')); print(d.get('best_raster','network'))")
BD=$(python3 -c "import json; d=json.load(open('$OUT/gpu_check.json')); print(d.get('best_block_dim',32))")
echo "best rasteriser $RASTER block_dim $BD"
TRACKERD_RASTER=$RASTER TRACKERD_BLOCK_DIM=$BD python3 scripts/bench.py --devices cpu,cuda:0 --frames 100 --cpu-frames ${CPU_FRAMES:-100} \
  --json $OUT/bench.json 2>&1 | grep -v "^Module\|took\|^Warp\|CUDA Toolkit\|Devices:\|\"c\|Kernel cache\|cache/warp" | tee $OUT/bench.log
if [ -n "$REC" ]; then
  for SPEED in 4 max; do
    TRACKERD_RASTER=$RASTER TRACKERD_BLOCK_DIM=$BD timeout 200 python3 -m trackerd replay $REC --speed $SPEED --lossless --loop --frames 1200 \
      --particles 300 --iterations 10 --device cuda:0 --timing $OUT/daemon_timing_$SPEED.jsonl --poses $OUT/daemon_poses_$SPEED.jsonl \
      --endpoint tcp://127.0.0.1:56$RANDOM 2>&1 | grep -v "INFO\|^Module\|took" | tail -25 | tee $OUT/daemon_$SPEED.log
    python3 scripts/timing_after_warmup.py $OUT/daemon_timing_$SPEED.jsonl --skip 25 | tee -a $OUT/daemon_$SPEED.log
  done
fi
