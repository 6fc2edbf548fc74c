#!/usr/bin/env bash
# Device runs behind docs/benchmarks.md and docs/accuracy.md, on a machine where the wheels of
# ../shared/gpu/README.md are installed under /tmp/site. Usage: scripts/gpu_session.sh OUTDIR PART
#   check      scripts/gpu_check.py: CUDA against CPU kernels, graph replay, per-kernel profile
#   bench      trackerd bench --defaults: the shipped tracker and the paper's configuration
#   accuracy   trackerd bench accuracy over the clips in ./mocap (TRACKER: extra tracker JSON,
#              PROCESSING: extra processing JSON, SPLIT, SEEDS, LIMIT seconds, TAG names the output)
#   pipeline   trackerd bench --pipeline and the daemon replaying a synthetic recording
#   cudatests  the tests marked cuda (tests/test_cuda.py): the CUDA path against the CPU reference
#              (needs pytest, pyzmq and msgspec wheels under /tmp/site)
#   batch      trackerd batch of N (default 32) seeds of one synthetic recording on the local backend
#              (CPUS workers sharing the GPU) against trackerd track one seed at a time
#   replay     replay --speed max --lossless of a synthetic recording (SIZE, default 480x270; FRAMES,
#              default 240) with host and with device processing, and the timing summaries
#   long       replay --speed 0.1 --live of the quick-start clip rendered at 250 fps (REC, default
#              /tmp/long250: 2069 frame sets released 25 a second, a 25 fps rig's rate over a run of
#              more than 2,000 sets without a loop), and the summary after the first 25 sets
# Full output goes to OUTDIR/PART*.log and OUTDIR/*.json; the card is in OUTDIR/card.txt.
set -uo pipefail
OUT=${1:?out dir}; PART=${2:?part}
export PYTHONUNBUFFERED=1 PYTHONPATH=/tmp/site:$PWD
F='^Module\|took\|^Warp\|CUDA Toolkit\|Devices:\|"c\|Kernel cache\|cache/warp'
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,driver_version,clocks.max.sm --format=csv,noheader > "$OUT/card.txt"
python3 -c "import warp; print('warp', warp.__version__)" >> "$OUT/card.txt"
case $PART in
  check)
    python3 scripts/gpu_check.py --out "$OUT" 2>&1 | grep -v "$F" | tee "$OUT/check.log" | tail -25 ;;
  bench)
    python3 -m trackerd bench --devices cuda:0 --defaults --frames 100 --json "$OUT/bench.json" 2>&1 \
      | grep -v "$F" | tee "$OUT/bench.log" | tail -25 ;;
  accuracy)
    TAG=${TAG:-defaults}; TRACKER=${TRACKER:-"{}"}; PROCESSING=${PROCESSING:-"{}"}
    python3 -m trackerd bench accuracy --mocap mocap --device cuda:0 --seeds "${SEEDS:-1-8}" \
      --workers "${WORKERS:-8}" --time-limit "${LIMIT:-420}" --renders /tmp/acc-renders --split "${SPLIT:-all}" \
      --tracker "$TRACKER" --processing "$PROCESSING" --json "$OUT/accuracy_$TAG.json" 2>&1 | grep -v "$F" \
      | tee "$OUT/accuracy_$TAG.log" | tail -60 ;;
  pipeline)
    python3 -m trackerd bench --pipeline --device cuda:0 --json "$OUT/pipeline.json" 2>&1 \
      | grep -v "$F" | tee "$OUT/pipeline.log" | tail -30 ;;
  cudatests)
    python3 -m pytest -q -m cuda tests/ -p no:cacheprovider 2>&1 | grep -v "$F" | tee "$OUT/cudatests.log" | tail -30 ;;
  batch)
    REC=/tmp/rec_batch; N=${N:-32}
    [ -d "$REC" ] || python3 -m trackerd synth --out "$REC" --cameras 4 > "$OUT/synth_batch.log" 2>&1
    T0=$(date +%s.%N)
    for S in 1 2; do
      python3 -m trackerd track "$REC" --device cuda:0 --seed $S --out "/tmp/seq_$S.jsonl" > "$OUT/seq_$S.log" 2>&1
    done
    T1=$(date +%s.%N)
    python3 -m trackerd batch "$REC" --out /tmp/batch_out --seeds "1-$N" --device cuda:0 --backend local \
      --cpus "${CPUS:-16}" --quiet > "$OUT/batch.log" 2>&1
    T2=$(date +%s.%N)
    cp /tmp/batch_out/summary.json "$OUT/batch_summary.json"
    python3 - "$T0" "$T1" "$T2" "$N" /tmp/rec_batch <<'PY' | tee "$OUT/batch.txt"
import json, sys
t0, t1, t2, n = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3]), int(sys.argv[4])
frames = sum(1 for _ in open("/tmp/seq_1.jsonl"))
seq = 2 * frames / (t1 - t0)
bat = n * frames / (t2 - t1)
print(json.dumps({"frames_per_track": frames, "sequential_tracks": 2, "sequential_s": round(t1 - t0, 2),
                  "sequential_fps": round(seq, 1), "batch_tracks": n, "batch_s": round(t2 - t1, 2),
                  "batch_fps": round(bat, 1), "speedup": round(bat / seq, 2)}))
PY
    ;;
  long)
    REC=${REC:-/tmp/long250}
    [ -d "$REC" ] || python3 -m trackerd synth --out "$REC" --cameras 4 --fps 250 > "$OUT/synth_long.log" 2>&1
    python3 -m trackerd replay "$REC" --speed 0.1 --live --device cuda:0 --timing "$OUT/replay_long.jsonl" \
      --poses "$OUT/poses_long.jsonl" > "$OUT/replay_long.log" 2>&1
    grep "body fit" "$OUT/replay_long.log" | cut -c1-120
    python3 scripts/timing_after_warmup.py "$OUT/replay_long.jsonl" --skip 25 | tee "$OUT/timing_long.json" ;;
  replay)
    SIZE=${SIZE:-480x270}; REC=/tmp/rec_$SIZE
    [ -d "$REC" ] || python3 -m trackerd synth --out "$REC" --cameras 4 --size "$SIZE" --frames "${FRAMES:-240}" \
      > "$OUT/synth_$SIZE.log" 2>&1
    for P in host auto; do
      python3 -m trackerd replay "$REC" --speed max --lossless --device cuda:0 --processing-device $P \
        --tracking-size 480x270 --timing "$OUT/replay_${SIZE}_$P.jsonl" --poses "$OUT/poses_${SIZE}_$P.jsonl" \
        > "$OUT/replay_${SIZE}_$P.log" 2>&1
      grep -m1 "processing on" "$OUT/replay_${SIZE}_$P.log"
      python3 -m trackerd timing "$OUT/replay_${SIZE}_$P.jsonl" | tee "$OUT/timing_${SIZE}_$P.txt" | head -12
    done ;;
  *) echo "unknown part $PART"; exit 2 ;;
esac
