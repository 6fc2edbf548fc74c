#!/usr/bin/env bash
# Device runs for docs/benchmarks.md. Usage: scripts/gpu_session.sh OUTDIR PART [REC]
#   PART=gpu:    correctness (CUDA vs CPU for every rasteriser variant), graph vs direct, per-kernel
#                profile, rasteriser tuning (threads per (particle, camera) x cameras per block), the
#                compiler's resource report and an Nsight Compute profile of the rasteriser, and the
#                variants fast math and unrolled cone loops
#   PART=gpubench: Table I on CPU and GPU in one run (speed-up) and the GPU sweeps with the best
#                variant (default and rows-only outline)
#   PART=cpu:    the Table I grid on CPU and GPU in one run (speed-up column)
#   PART=mini:   a few minutes' lease: speed-up at 1000, the 300 / 10,000 sweep, correctness, the
#                daemon as fast as possible, the inner-edge term
#   PART=accuracy: many seeds of many tracker configurations (scripts/accuracy_sweep.py) on REC,
#                a recording with ground truth; the rows go straight to OUTDIR/accuracy_sweep.jsonl
#   PART=daemoncfg: the daemon on REC as fast as possible with the default and with config file CFG
#                (environment), and paced at 1x with CFG
#   PART=daemon: the image-processing pool (1..8 workers) and the daemon on recording REC: paced at
#                its own frame rate (1x), and as fast as possible (lossless: on-demand reading)
set -uo pipefail
FINAL=${1:?out dir}; PART=${2:-gpu}; REC=${3:-}
# the device tool brings back at most 8 files: work in a scratch folder, pack it into one archive
OUT=/tmp/trackerd_$PART; rm -rf $OUT; mkdir -p $OUT
trap 'tar czf $FINAL/$PART.tgz -C /tmp trackerd_$PART' EXIT
export PYTHONUNBUFFERED=1
F='^Module\|took\|^Warp\|CUDA Toolkit\|Devices:\|"c\|Kernel cache\|cache/warp'
nvidia-smi --query-gpu=name,driver_version,clocks.sm,clocks.max.sm,temperature.gpu --format=csv | tee $OUT/card_$PART.txt
best() { python3 -c "import json; d=json.load(open('$OUT/gpu_check.json' if '$1'=='x' else '/tmp/trackerd_best.json')); print(d['best_block_dim'], d['best_cams_per_block'])"; }
# the daemon on recording REC, 300 x 10 on cuda:0: replay NAME "ARGS" TIMEOUT_S (log and timing in $OUT)
replay() {
  timeout $3 python3 -m trackerd replay $REC $2 --lossless --particles 300 --iterations 10 --device cuda:0 \
    --timing $OUT/daemon_timing_$1.jsonl --endpoint tcp://127.0.0.1:5$((RANDOM % 1000 + 6000)) 2>&1 \
    | grep -v "INFO\|$F" | tail -24 > $OUT/daemon_$1.log
  python3 scripts/timing_after_warmup.py $OUT/daemon_timing_$1.jsonl --skip 25 >> $OUT/daemon_$1.log 2>&1
}
if [ "$PART" = gpu ]; then
  python3 scripts/gpu_check.py --out $OUT 2>&1 | grep -v "$F" > $OUT/gpu_check.log
  cp $OUT/gpu_check.json /tmp/trackerd_best.json
  read BD CPB < <(best x)
  echo "best $BD $CPB" | tee $OUT/best.txt
  # the compiler's resource report (registers, stack frame, spills) of the rasteriser
  for f in $(find ~/.cache/warp -name "*fitness*.cubin" 2>/dev/null); do
    cuobjdump -res-usage "$f" 2>&1 | grep -A1 "rasterize" | head -8
  done > $OUT/res_usage.txt
  head -c 3000 $OUT/res_usage.txt
  [ "${NCU:-0}" = 1 ] && timeout 240 ncu --kernel-name regex:rasterize_fitness --launch-skip 10 --launch-count 1 \
    --section SpeedOfLight --section Occupancy --section LaunchStats --section WarpStateStats \
    --section MemoryWorkloadAnalysis python3 scripts/profile_raster.py --particles 10000 \
    --block-dim $BD --cams-per-block $CPB > $OUT/ncu_raster.txt 2>&1
  grep -v "$F" $OUT/ncu_raster.txt | grep -i "duration\|throughput\|occupancy\|registers\|block limit\|stall\|local\|warp cycles\|issued\|L1/TEX hit\|L2 hit\|==PROF==\|error" | head -60
  # variants, each in its own process (module options are per process): fast math; the cone loops
  # unrolled as Warp does by default (max_unroll 16: the kernels before this change)
  mkdir -p $OUT/fastmath $OUT/unroll16
  [ "${FASTMATH:-0}" = 1 ] && TRACKERD_FAST_MATH=1 python3 scripts/gpu_check.py --quick --out $OUT/fastmath 2>&1 | grep -v "$F" > $OUT/fastmath/gpu_check.log
  TRACKERD_MAX_UNROLL=16 python3 scripts/gpu_check.py --quick --out $OUT/unroll16 2>&1 | grep -v "$F" > $OUT/unroll16/gpu_check.log
  tail -14 $OUT/gpu_check.log; [ "${FASTMATH:-0}" = 1 ] && { echo "== fast math"; grep -v "^pass" $OUT/fastmath/gpu_check.log | tail -12; }
  echo "== unroll 16"; grep -v "^pass" $OUT/unroll16/gpu_check.log | tail -12
elif [ "$PART" = compact ]; then
  # everything that matters in one short run (little device time left), most important first; each
  # log is copied to the output folder as soon as it is written (a run cut short keeps what it did)
  trap 'tar czf $FINAL/$PART.tgz -C /tmp trackerd_$PART' TERM INT
  python3 scripts/gpu_check.py --quick --out $OUT 2>&1 | grep -v "$F" > $OUT/gpu_check.log
  cp $OUT/gpu_check.log $OUT/card_$PART.txt $FINAL/
  cp $OUT/gpu_check.json /tmp/trackerd_best.json
  read BD CPB < <(best x)
  export TRACKERD_BLOCK_DIM=$BD TRACKERD_CAMS_PER_BLOCK=$CPB
  python3 scripts/bench.py --devices cpu,cuda:0 --cameras 4 --particles 300,1000 --cpu-frames 10 --frames 100 \
    --sweep-particles 10000 --sweep-sizes '' --json $OUT/bench.json 2>&1 | grep -v "$F" > $OUT/bench.log
  cp $OUT/bench.log $OUT/bench.json $FINAL/
  replay 1x "--speed 1" 100; cp $OUT/daemon_1x.log $FINAL/
  replay max "--speed max" 100; cp $OUT/daemon_max.log $FINAL/
  # the inner-edge term (tracker option inner_edges): its cost on the GPU
  python3 scripts/bench.py --devices cuda:0 --cameras 4 --particles 300,1000 --frames 100 --inner-edges 8 \
    --sweep-particles 10000 --sweep-sizes '' --json $OUT/bench_inner8.json 2>&1 | grep -v "$F" > $OUT/bench_inner8.log
  cp $OUT/bench_inner8.log $FINAL/
  mkdir -p $OUT/unroll16
  TUNE_GRID=32x1 TRACKERD_MAX_UNROLL=16 python3 scripts/gpu_check.py --quick --out $OUT/unroll16 2>&1 | grep -v "$F" > $OUT/unroll16/gpu_check.log
  grep -v "^pass" $OUT/gpu_check.log | tail -12; echo "== unroll 16"; grep "pass\|CUDA" $OUT/unroll16/gpu_check.log
  grep "ms" $OUT/bench.log | head -8; echo "== inner edges 8"; grep "ms" $OUT/bench_inner8.log | head -4
  for N in 1x max; do echo "== $N"; grep "replay finished\|end_to_end  \|processing  \|estimation  \|deadline misses" $OUT/daemon_$N.log; grep -A3 end_to_end_ms $OUT/daemon_$N.log | head -4; done
elif [ "$PART" = mini ]; then
  # the least that answers the open targets, for a lease of a few minutes: speed-up at 1000 and the
  # 300 / 10,000 sweep (default block), correctness of every variant, the daemon as fast as possible
  trap 'tar czf $FINAL/$PART.tgz -C /tmp trackerd_$PART' TERM INT
  python3 scripts/bench.py --devices cpu,cuda:0 --cameras 4 --particles 1000 --cpu-frames 5 --frames 100 \
    --sweep-particles 300,10000 --sweep-sizes '' --json $OUT/bench.json 2>&1 | grep -v "$F" > $OUT/bench.log
  cp $OUT/bench.log $OUT/card_$PART.txt $FINAL/
  TUNE_GRID=32x1,32x2 python3 scripts/gpu_check.py --quick --out $OUT 2>&1 | grep -v "$F" > $OUT/gpu_check.log
  cp $OUT/gpu_check.log $FINAL/
  [ -n "$REC" ] && { replay max "--speed max" 80; cp $OUT/daemon_max.log $FINAL/; }
  python3 scripts/bench.py --devices cuda:0 --cameras 4 --particles 1000 --frames 100 --inner-edges 8 \
    --sweep-particles 10000 --sweep-sizes '' --json $OUT/bench_inner8.json 2>&1 | grep -v "$F" > $OUT/bench_inner8.log
  cp $OUT/bench_inner8.log $FINAL/
  # the automatic start spread over frames (tracker.init_slice): its worst frame against the whole start
  [ -n "$REC" ] && { replay slice2 "--speed max --tracker {\"init_slice\":2}" 80; cp $OUT/daemon_slice2.log $FINAL/; }
  grep "ms\|speed" $OUT/bench.log | head -12; grep -v "^pass" $OUT/gpu_check.log | tail -10
  for N in max slice2; do echo "== $N"; grep "replay finished\|end_to_end  \|deadline misses" $OUT/daemon_$N.log; grep -A3 end_to_end_ms $OUT/daemon_$N.log | head -4; done
  grep "ms" $OUT/bench_inner8.log | head -3
elif [ "$PART" = accuracy ]; then
  # many seeds of many tracker configurations on recording REC (docs/accuracy.md): the defaults,
  # two passes, the paper's fitness and the Fig. 10 grid; RUNS_FILE: a file of --run LABEL=JSON lines
  # in place of this list
  RUNS=(
    --run 'default={}'
    --run 'default_2pass={"passes":2,"adopt":true}'
    --run 'fore4={"tracker":{"forearm_reset_every":4}}'
    --run 'fore8={"tracker":{"forearm_reset_every":8}}'
    --run 'fore3={"tracker":{"forearm_reset_every":3}}'
    --run 'fore4_r8={"tracker":{"forearm_reset_every":4,"limb_reset_every":8}}'
    --run 'fore4_2pass={"tracker":{"forearm_reset_every":4},"passes":2,"adopt":true}'
    --run 'fore4_swap16={"tracker":{"forearm_reset_every":4,"leg_swap_every":16}}'
    --run 'fore4_i20={"tracker":{"forearm_reset_every":4,"iterations":20}}'
    --run 'fore4_p1000_i20={"tracker":{"forearm_reset_every":4,"particles":1000,"iterations":20}}'
    --run 'paper_fitness={"tracker":{"inner_edges":0},"processing":{"edge_method":"silhouette"}}'
    --run 'body_rec={"body":"recording"}'
    --run 'body_rec_i20={"body":"recording","tracker":{"iterations":20}}'
    --run 'body_rec_p1000_i20={"body":"recording","tracker":{"particles":1000,"iterations":20}}'
    --run 'old_default={"tracker":{"inner_edges":0,"w":0.7,"c1":1.5,"c2":1.5,"speed":{"position":0.3,"orientation":0.6,"spine":0.6,"legs":4.0},"limb_reset_every":8,"joint_motion_gain":0.5},"processing":{"edge_method":"silhouette"}}'
  )
  # the paper's Fig. 10 grid with the defaults: particles 100, 300, 1000 x iterations 5, 10, 20
  for P in 100 300 1000; do for K in 5 10 20; do
    RUNS+=(--run "grid_p${P}_i${K}={\"tracker\":{\"particles\":$P,\"iterations\":$K}}")
  done; done
  # RUNS_FILE: one LABEL=JSON per line, instead of the list above
  if [ -n "${RUNS_FILE:-}" ]; then RUNS=(); while IFS= read -r L; do [ -n "$L" ] && RUNS+=(--run "$L"); done < "$RUNS_FILE"; fi
  python3 scripts/accuracy_sweep.py $REC --device ${DEVICE:-cuda:0} --seeds 1-2 --frames 3 --out $OUT/warmup.jsonl \
    --run 'default={}' 2>&1 | grep -v "$F" | tail -3
  python3 scripts/accuracy_sweep.py $REC --device ${DEVICE:-cuda:0} --seeds ${SEEDS:-1-12} --workers ${WORKERS:-6} \
    --time-limit ${LIMIT:-400} --out $FINAL/accuracy_sweep.jsonl "${RUNS[@]}" 2>&1 | grep -v "$F" > $OUT/sweep.log
  tail -40 $OUT/sweep.log
elif [ "$PART" = daemoncfg ]; then
  # the daemon on REC with the configuration file CFG against the default, on the same card
  for RUN in "def_max|--speed max" "cfg_max|--speed max -c ${CFG:?CFG=config.yaml}" "cfg_1x|--speed 1 -c $CFG"; do
    NAME=${RUN%%|*}; replay $NAME "${RUN#*|}" 150
    echo "== $NAME"; grep "replay finished\|end_to_end  \|processing  \|estimation  \|deadline misses" $OUT/daemon_$NAME.log
    grep -A3 end_to_end_ms $OUT/daemon_$NAME.log | head -4
  done
elif [ "$PART" = gpubench ]; then
  read BD CPB < <(best y) || { BD=32; CPB=1; }
  TRACKERD_BLOCK_DIM=$BD TRACKERD_CAMS_PER_BLOCK=$CPB python3 scripts/bench.py --devices cpu,cuda:0 --frames 100 \
    --cpu-frames ${CPU_FRAMES:-20} --json $OUT/bench_gpu.json 2>&1 | grep -v "$F" > $OUT/bench_gpu.log
  TRACKERD_BLOCK_DIM=$BD TRACKERD_CAMS_PER_BLOCK=$CPB python3 scripts/bench.py --devices cuda:0 --frames 100 \
    --outline rows --cameras 4 --sweep-sizes '' --json $OUT/bench_gpu_rows.json 2>&1 | grep -v "$F" > $OUT/bench_gpu_rows.log
  grep "sweep particles" $OUT/bench_gpu.log $OUT/bench_gpu_rows.log; grep -A12 "^## Table I" $OUT/bench_gpu.log
elif [ "$PART" = cpu ]; then
  read BD CPB < <(best y) || { BD=32; CPB=1; }
  TRACKERD_BLOCK_DIM=$BD TRACKERD_CAMS_PER_BLOCK=$CPB python3 scripts/bench.py --devices cpu,cuda:0 --frames 100 \
    --cpu-frames 30 --sweep-particles '' --sweep-sizes '' --json $OUT/bench.json 2>&1 | grep -v "$F" | tee $OUT/bench.log | tail -16
else
  read BD CPB < <(best y) || { BD=32; CPB=1; }
  export TRACKERD_BLOCK_DIM=$BD TRACKERD_CAMS_PER_BLOCK=$CPB
  python3 scripts/bench_processing.py --recording $REC --tracking-size 480x270 \
    --workers 1 2 4 8 --num-frames 300 --json $OUT/processing.json 2>&1 | grep -v "$F" | tee $OUT/processing.log
  for RUN in "1x|--speed 1" "max|--speed max"; do
    NAME=${RUN%%|*}; replay $NAME "${RUN#*|}" 150
    echo "== $NAME"; grep "replay finished\|end_to_end  \|processing  \|estimation  \|deadline misses\|drops:" $OUT/daemon_$NAME.log
  done
fi
