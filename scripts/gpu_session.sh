#!/usr/bin/env bash
# Device runs for docs/benchmarks.md. Usage: scripts/gpu_session.sh OUTDIR PART [REC]
#   PART=gpu: correctness (CUDA vs CPU), graph vs direct, per-kernel profile, block_dim tuning,
#             the GPU columns and sweeps, and the daemon benchmark on recording REC
#   PART=cpu: the Table I grid on CPU and GPU in one run (speed-up column)
set -uo pipefail
OUT=${1:?out dir}; PART=${2:-gpu}; REC=${3:-}
export PYTHONUNBUFFERED=1
F='^Module\|took\|^Warp\|CUDA Toolkit\|Devices:\|"c\|Kernel cache\|cache/warp'
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm,temperature.gpu --format=csv | tee $OUT/card_$PART.txt
if [ "$PART" = gpu ]; then
  python3 scripts/gpu_check.py --out $OUT 2>&1 | grep -v "$F" | tee $OUT/gpu_check.log
  BD=$(python3 -c "import json; print(json.load(open('$OUT/gpu_check.json'))['best_block_dim'])")
  echo "$BD" | tee $OUT/best.txt > /tmp/trackerd_best.txt
  TRACKERD_BLOCK_DIM=$BD python3 scripts/bench.py --devices cuda:0 --frames 100 \
    --json $OUT/bench_gpu.json 2>&1 | grep -v "$F" | tee $OUT/bench_gpu.log
  if [ -n "$REC" ]; then
    for SPEED in 4 max; do
      TRACKERD_BLOCK_DIM=$BD timeout 150 python3 -m trackerd replay $REC --speed $SPEED --lossless --loop \
        --frames 1000 --particles 300 --iterations 10 --device cuda:0 --timing $OUT/daemon_timing_$SPEED.jsonl \
        --endpoint tcp://127.0.0.1:5$((RANDOM % 1000 + 6000)) 2>&1 | grep -v "INFO\|$F" | tail -22 > $OUT/daemon_$SPEED.log
      python3 scripts/timing_after_warmup.py $OUT/daemon_timing_$SPEED.jsonl --skip 25 | tee -a $OUT/daemon_$SPEED.log
    done
  fi
else
  read BD < /tmp/trackerd_best.txt 2>/dev/null || BD=32
  TRACKERD_BLOCK_DIM=$BD python3 scripts/bench.py --devices cpu,cuda:0 --frames 100 --cpu-frames 100 \
    --sweep-particles '' --sweep-sizes '' --json $OUT/bench.json 2>&1 | grep -v "$F" | tee $OUT/bench.log
fi
