#!/usr/bin/env bash
# The GPU test and benchmark suite in one command, for an NVIDIA GPU with nvcc (built for sm_90,
# H100/H200, unless TORCH_CUDA_ARCH_LIST says otherwise). Run it from the repository root:
#   bash benchmarks/gpu_suite.sh [build] [warm-compile] [test|test-cuda] [sanitize] [bench] [bench-ab] [timing] [ncu]
#                                [ncu-ops] [bench-train] [bench-data] [bench-legs] [bench-concat] [bench-inference]
#                                [profile] [train] [summary] | proof
# Steps (default: build test bench sanitize):
#   proof        every headline figure at this commit, on a bare machine, within 9 minutes: build; warm-compile
#                and sanitize (memcheck on the newest kernels) behind test-cuda (-n 8, one thread a worker); then
#                bench-concat, bench (the lookups, float32), bench-train (configs d and k), bench-inference
#                (384x1248) and summary; the logs are packed into $OUT/logs.tar.gz
#   build        compiles the extension in place (and each A/B tree, see bench-ab)
#   warm-compile starts, in the background, untimed runs of bench-train's configs (TRAIN_CONFIGS, default d and k)
#                and of bench-inference, one process each, so that their torch.compile work (minutes of the host's
#                CPU) fills Inductor's caches while the tests run; the first timing step waits for them (at most
#                WARM_SECONDS from their start, default 300); WARM_COMPILE_THREADS caps each one's Inductor compile
#                workers (default all the host's; the proof gives 4)
#   test         the whole test suite; test-cuda only the CUDA tests (TEST_SELECT: a pytest -k filter; TEST_THREADS:
#                each worker's OMP_NUM_THREADS, default torch's)
#   sanitize     compute-sanitizer memcheck and racecheck over the CUDA op tests, the test files side by side;
#                SANITIZE_BEHIND=1 runs it behind the steps that follow, until the first timing step
#   bench        benchmarks/bench_ops.py in float32 and bfloat16 (BENCH_DTYPES, BENCH_ARGS)
#   bench-ab     this tree's ops against other trees in the same run: AB_BASE names their folders
#                (ab_* folders are git-ignored: `mkdir ab_base && git archive main | tar -x -C ab_base`)
#   timing, ncu  gwc_volume's time split (bench_gwc_timing.py), plain or under Nsight Compute
#   ncu-ops      Nsight Compute (speed of light, memory, warp stalls, occupancy) on the kernels the gaps to the
#                goals lie in: concat_volume_conv3d's two gathers in bfloat16 at the stem shape, and the IGEV lookup's
#                kernels at its training shape (logs ncu_concat.log and ncu_lookup.log)
#   bench-train  benchmarks/bench_train.py: training-step throughput of each path
#   bench-data   benchmarks/bench_synthetic.py: the synthetic training stream's pairs/s with WORKERS
#                (default 14, as benchmarks/gpu_train.sh) and rendered on the GPU in batches of
#                RENDER_BATCHES (default 64 128; eager and fused, the scenes drawn by WORKERS): set them beside the step's rate
#   bench-legs   the training loop end to end: two LEG_SECONDS legs (default 90, the compile included) of the paper
#                recipe from scratch, (d)'s path with the pairs from WORKERS CPU workers, then train's default ((k))
#                with the pairs rendered on the GPU; each leg's metrics go to $OUT/leg_<d|k>.jsonl
#   bench-concat benchmarks/bench_concat_conv.py: concat_volume_conv3d against cost_volume + conv3d (and on each
#                AB_BASE tree's msdc_ext, in the same run: concat_conv_<base>.json)
#   bench-inference  python -m msdc_ext bench --inference: B=1 latency of each inference path (inference.jsonl;
#                INFERENCE_ARGS adds options, e.g. --sizes 384x1248)
#   summary      benchmarks/summarize_gpu_run.py: the JSON under $OUT as one table, beside the goals
#   profile      benchmarks/profile_step.py: where a training step's GPU time goes
#   train        one time-boxed leg of benchmarks/gpu_train.sh, until 90 s before DEADLINE (split, fp16 export, two
#                evals, demo unless DEMO=0)
# JSON goes under $OUT (default runs/gpu_suite), logs under $LOG_DIR (default $OUT; for proof a
# temporary folder, packed into $OUT/logs.tar.gz); a summary prints last.
set -uo pipefail
export OUT=${OUT:-runs/gpu_suite}
ROOT=$PWD
# The in-place build is imported from the repo root (benchmarks/ scripts need it on the path).
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TORCH_CUDA_ARCH_LIST=${TORCH_CUDA_ARCH_LIST:-9.0} MAX_JOBS=${MAX_JOBS:-16}
steps=${*:-build test bench sanitize}
if [ "$steps" = proof ]; then  # each step's cap, unless set; DEADLINE keeps their sum within the 9 minutes
  steps="build warm-compile sanitize test-cuda bench-concat bench bench-train bench-inference summary"
  # one thread a test worker: 8 workers of 16 threads each would starve the background compile of the host's cores,
  # and WARM_COMPILE_THREADS Inductor workers a compile, so that the three compiles leave cores to the tests
  export PYTEST_ARGS=${PYTEST_ARGS:-"-n 8 --durations 15"} TEST_THREADS=${TEST_THREADS:-1} TEST_SECONDS=${TEST_SECONDS:-270}
  export WARM_COMPILE_THREADS=${WARM_COMPILE_THREADS:-4}
  export SANITIZE_TOOLS=${SANITIZE_TOOLS:-memcheck} SANITIZE_SECONDS=${SANITIZE_SECONDS:-150}
  export SANITIZE_BEHIND=${SANITIZE_BEHIND:-1}
  export SANITIZE_TESTS=${SANITIZE_TESTS:-"tests/test_volume_lookup.py tests/test_concat_volume_conv3d.py"}
  export CONCAT_SECONDS=${CONCAT_SECONDS:-60} BENCH_DTYPES=${BENCH_DTYPES:-float32} BENCH_SECONDS=${BENCH_SECONDS:-110}
  export BENCH_ARGS=${BENCH_ARGS:-"--ops corr_pyramid_lookup volume_pyramid_lookup --no-compile --repeats 6"}
  export TRAIN_CONFIGS=${TRAIN_CONFIGS:-dk} TRAIN_BENCH_SECONDS=${TRAIN_BENCH_SECONDS:-100}
  export INFERENCE_ARGS=${INFERENCE_ARGS:-"--sizes 384x1248"} INFERENCE_SECONDS=${INFERENCE_SECONDS:-120}
  export DEADLINE=${DEADLINE:-540}
  [ -n "${LOG_DIR:-}" ] || { LOG_DIR=$(mktemp -d); pack_logs=1; }  # packed into $OUT/logs.tar.gz: few files in $OUT
fi
LOG_DIR=${LOG_DIR:-$OUT}
mkdir -p "$OUT" "$LOG_DIR"
AB_BASE=${AB_BASE:-ab_base}
summary=()
note() { summary+=("$1"); echo "== $1"; }
# the proof's logs, packed after every step, so that a run cut short still returns those written so far
pack() { [ -z "${pack_logs:-}" ] || tar -czf "$OUT/logs.tar.gz" --warning=no-file-changed -C "$LOG_DIR" . || true; }

{ nvidia-smi; python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"; nvcc --version; } \
  > "$LOG_DIR/build.log" 2>&1
grep -E "H100|H200|torch|release" "$LOG_DIR/build.log"

# DEADLINE (seconds from the start, default 570) caps every step's timeout, so that the summary and
# the files under $OUT are written before a job's wall-clock limit (600 s by default).
DEADLINE=${DEADLINE:-570}
seconds_until() { local left=$(($1 - SECONDS)); echo $(( left > 1 ? left : 1 )); }  # at least 1: timeout 0 never ends
budget() { seconds_until $(( SECONDS + $1 < DEADLINE ? SECONDS + $1 : DEADLINE )); }
# timeout -k 10: SIGKILL 10 s after the SIGTERM, for a command that outlives it (train checkpoints and stops
# cleanly on SIGTERM, so a test that trains would go on to its next step)
behind=()  # "pid step start" of the steps that run behind the others (warm-compile, sanitize with SANITIZE_BEHIND)
run_behind() { "$@" & behind+=("$! $step $SECONDS"); }
settle() {  # before a timing step: nothing else runs on the machine
  local job pid name started
  for job in "${behind[@]}"; do
    read -r pid name started <<< "$job"
    wait "$pid"; note "$name rc=$? (done $((SECONDS - started)) s after its start)"
  done
  behind=()
}
warm_compile() {  # a process a config and one for inference, side by side, within WARM_SECONDS
  local end=$((SECONDS + $(budget ${WARM_SECONDS:-300}))) configs=${TRAIN_CONFIGS:-dk} pids=() pid i failed=0
  for ((i = 0; i < ${#configs}; i++)); do
    env ${WARM_COMPILE_THREADS:+TORCHINDUCTOR_COMPILE_THREADS=$WARM_COMPILE_THREADS} \
      timeout -k 10 $(seconds_until $end) python benchmarks/bench_train.py --configs "${configs:i:1}" --steps 1 \
      > "$LOG_DIR/warm_compile_${configs:i:1}.log" 2>&1 &
    pids+=($!)
  done
  env ${WARM_COMPILE_THREADS:+TORCHINDUCTOR_COMPILE_THREADS=$WARM_COMPILE_THREADS} \
    timeout -k 10 $(seconds_until $end) python -m msdc_ext bench --inference --steps 1 ${INFERENCE_ARGS:-} \
    > "$LOG_DIR/warm_compile_inference.log" 2>&1 &
  pids+=($!)
  for pid in "${pids[@]}"; do wait "$pid" || failed=1; done
  return $failed
}
sanitize() {  # each tool over the files, a process a file: the sanitizer's cost is the host's, per launch
  # gradcheck and opcheck launch thousands of tiny kernels: too slow under the sanitizer.
  # SANITIZE_SELECT narrows the tests (pytest -k) and SANITIZE_TESTS the files, for quick re-runs.
  local select=${SANITIZE_SELECT:-"not compile and not reduce_overhead and not gradcheck and not opcheck"}
  local files=${SANITIZE_TESTS:-"tests/test_cost_volume.py tests/test_soft_argmin.py tests/test_gwc_volume.py
    tests/test_upsample_soft_argmin.py tests/test_concat_volume_conv3d.py tests/test_corr_lookup.py
    tests/test_volume_lookup.py tests/test_autocast.py"}
  local tool file log pid status limit pids logs rc=0 tool_rc begin=$SECONDS
  for tool in ${SANITIZE_TOOLS:-memcheck racecheck}; do
    limit=$(budget ${SANITIZE_SECONDS:-150}) pids=() logs=() tool_rc=0
    for file in $files; do
      log="$LOG_DIR/sanitizer_${tool}_$(basename "$file" .py).log"
      env ${TEST_THREADS:+OMP_NUM_THREADS=$TEST_THREADS} timeout -k 10 $limit compute-sanitizer --tool $tool \
        --error-exitcode 3 python -m pytest -q -x -m cuda -k "$select" "$file" > "$log" 2>&1 &
      pids+=($!) logs+=("$log")
    done
    # the first failure's status
    for pid in "${pids[@]}"; do wait "$pid"; status=$?; [ $tool_rc -ne 0 ] || tool_rc=$status; done
    tail -qn 2 "${logs[@]}"
    echo "== compute-sanitizer $tool rc=$tool_rc ($((SECONDS - begin)) s)"; [ $rc -ne 0 ] || rc=$tool_rc
  done
  return $rc
}
for step in $steps; do
  case $step in bench*|timing|ncu*|profile|train) settle ;; esac
  start=$SECONDS
  if [ $((DEADLINE - SECONDS)) -lt 20 ]; then note "$step skipped: deadline"; continue; fi
  case $step in
    build)
      bases=()
      for base in $AB_BASE; do [ -d "$base" ] && bases+=("$base"); done
      export MAX_JOBS=$(( (MAX_JOBS + ${#bases[@]}) / (1 + ${#bases[@]}) ))  # the jobs shared, side by side
      pids=()
      for base in "${bases[@]}"; do
        (cd "$base" && FORCE_CUDA=1 python setup.py build_ext --inplace > "$LOG_DIR/build_$base.log" 2>&1) &
        pids+=($!)
      done
      FORCE_CUDA=1 python setup.py build_ext --inplace >> "$LOG_DIR/build.log" 2>&1
      rc=$?; grep -E "msdc_ext:|error" "$LOG_DIR/build.log" | head -20
      for i in "${!pids[@]}"; do
        wait ${pids[$i]} || { tail -20 "$LOG_DIR/build_${bases[$i]}.log"; note "build of ${bases[$i]} FAILED"; }
      done
      [ $rc -ne 0 ] && { tail -40 "$LOG_DIR/build.log"; note "build FAILED"; break; } ;;
    warm-compile)
      run_behind warm_compile; rc=behind ;;
    test)
      # PYTEST_ARGS: e.g. "-n 6" (with pytest-xdist) for a shorter run
      env ${TEST_THREADS:+OMP_NUM_THREADS=$TEST_THREADS} timeout -k 10 $(budget 240) python -m pytest -q -rs ${PYTEST_ARGS:-} tests \
        > "$LOG_DIR/pytest.log" 2>&1
      rc=$?; tail -15 "$LOG_DIR/pytest.log" ;;
    test-cuda)  # only the tests that touch the GPU (TEST_SELECT: a pytest -k filter)
      env ${TEST_THREADS:+OMP_NUM_THREADS=$TEST_THREADS} timeout -k 10 $(budget ${TEST_SECONDS:-200}) \
        python -m pytest -q -rs ${PYTEST_ARGS:-} -m cuda -k "${TEST_SELECT:-}" tests > "$LOG_DIR/pytest.log" 2>&1
      rc=$?; tail -15 "$LOG_DIR/pytest.log" ;;
    sanitize)  # SANITIZE_BEHIND=1: behind the steps that follow, until the first timing step
      if [ -n "${SANITIZE_BEHIND:-}" ]; then run_behind sanitize; rc=behind; else sanitize; rc=$?; fi ;;
    bench)  # BENCH_DTYPES narrows the dtypes, BENCH_SECONDS caps each, BENCH_ARGS adds options (--ops ...);
            # torch.compile baselines only in float32
      rc=0
      for dtype in ${BENCH_DTYPES:-float32 bfloat16}; do
        extra=$([ "$dtype" = float32 ] || echo "--no-compile --repeats 30")
        timeout -k 10 $(budget ${BENCH_SECONDS:-300}) python benchmarks/bench_ops.py --device cuda --dtype $dtype $extra ${BENCH_ARGS:-} \
          --json "$OUT/ops_cuda_$dtype.json" 2>&1 | tee -a "$LOG_DIR/bench.log"
        rc=$((rc | $?))
      done ;;
    bench-ab)  # BENCH_ARGS as for bench (--ops ..., --dtype ...); AB_ROUNDS alternations of each base and this tree
      rc=0
      for base in $AB_BASE; do
        timeout -k 10 $(budget ${BENCH_SECONDS:-300}) python benchmarks/bench_ab.py --base "$base" --rounds ${AB_ROUNDS:-2} \
          --device cuda ${BENCH_ARGS:-} --json "$OUT/ab_$base.json" 2>&1 | tee -a "$LOG_DIR/bench_ab.log"
        rc=$((rc | PIPESTATUS[0]))
      done ;;
    timing|ncu)  # this tree's bench_gwc_timing.py on each tree's msdc_ext: the same timing code on all
      rc=0
      for tree in . $AB_BASE; do
        [ -d "$tree" ] || continue
        name=$([ "$tree" = . ] && echo this || basename "$tree")
        if [ "$step" = timing ]; then
          command=(python "$PWD/benchmarks/bench_gwc_timing.py")
        else  # the second fwd and bwd launches, at the card's own clocks
          command=(ncu --clock-control none -k regex:gwc --launch-skip 2 --launch-count 2 --section SpeedOfLight
                   --section Occupancy --section WarpStateStats --section MemoryWorkloadAnalysis
                   python "$PWD/benchmarks/bench_gwc_timing.py" --profile)
        fi
        (cd "$tree" && PYTHONPATH=$PWD timeout -k 10 $(budget 90) "${command[@]}") > "$LOG_DIR/${step}_$name.log" 2>&1
        tree_rc=$?; rc=$((rc | tree_rc))
        echo "-- $step $name rc=$tree_rc"; tail -12 "$LOG_DIR/${step}_$name.log"
      done ;;
    ncu-ops)  # the kernels at the card's own clocks, a few launches each after the first ones (warm-up)
      sections="--section SpeedOfLight --section MemoryWorkloadAnalysis --section WarpStateStats --section Occupancy
                --section LaunchStats"
      timeout -k 10 $(budget 150) ncu --clock-control none --kernel-name-base demangled -k regex:gather_ \
        --launch-skip 4 --launch-count 4 $sections python benchmarks/bench_concat_conv.py --dtypes bfloat16 \
        --repeats 1 > "$LOG_DIR/ncu_concat.log" 2>&1
      rc=$?
      timeout -k 10 $(budget 150) ncu --clock-control none --kernel-name-base demangled -k regex:"lookup|gradient" \
        --launch-skip 10 --launch-count 8 $sections python benchmarks/bench_ops.py --device cuda \
        --ops volume_pyramid_lookup --ext-only --no-compile --repeats 1 > "$LOG_DIR/ncu_lookup.log" 2>&1
      rc=$((rc | $?))
      grep -hE "^  [^ ].*\(|Duration|DRAM Throughput|Memory Throughput|L1/TEX Hit|L2 Hit|Achieved Occupancy|Registers" \
        "$LOG_DIR/ncu_concat.log" "$LOG_DIR/ncu_lookup.log" | cut -c1-160 | head -100 ;;
    bench-train)  # TRAIN_CONFIGS: which of bench_train.py's configs (default all)
      timeout -k 10 $(budget ${TRAIN_BENCH_SECONDS:-300}) python benchmarks/bench_train.py --configs "${TRAIN_CONFIGS:-abcdefghijklm}" \
        --json "$OUT/train_cuda.json" 2>&1
      rc=$? ;;
    bench-data)
      timeout -k 10 $(budget 120) python benchmarks/bench_synthetic.py --workers ${WORKERS:-14} --batches 60 \
        --json "$OUT/data_stream.json" 2>&1
      rc=$?
      timeout -k 10 $(budget 240) python benchmarks/bench_synthetic.py --workers --render-batches ${RENDER_BATCHES:-64 128} \
        --draw-workers ${WORKERS:-14} --batches 20 --json "$OUT/data_stream_gpu.json" 2>&1
      rc=$((rc | $?)) ;;
    bench-legs)  # a leg's run folder (its checkpoint) is temporary: only its metrics come back
      rc=0
      for leg in "d cpu --no-fused-stem --no-channels-last" "k cuda"; do
        read -r name data extra <<< "$leg"
        run=$(mktemp -d)
        timeout -k 10 $(budget $((${LEG_SECONDS:-90} + 60))) python -m msdc_ext train --model paper --max-disp 192 \
          --crop 256 512 --batch-size 8 --amp bf16 --data-device $data --workers ${WORKERS:-14} $extra \
          --time-limit ${LEG_SECONDS:-90} --log-every 20 --eval-every 1000000 --checkpoint-every 1000000 --val-size 0 \
          --no-progress --no-tensorboard --out-dir "$run" > "$LOG_DIR/leg_$name.log" 2>&1
        rc=$((rc | $?))
        cp "$run/metrics.jsonl" "$OUT/leg_$name.jsonl"; rm -rf "$run"
        tail -3 "$LOG_DIR/leg_$name.log"
      done ;;
    bench-concat)  # this tree's script on this tree's msdc_ext, then on each AB_BASE tree's (concat_conv_<base>.json)
      rc=0 out=$(cd "$OUT" && pwd)
      for tree in . $AB_BASE; do
        [ -d "$tree" ] || continue
        name=concat_conv$([ "$tree" = . ] || echo "_$(basename "$tree")")
        [ "$tree" = . ] || echo "-- bench-concat on $tree"
        (cd "$tree" && PYTHONPATH=$PWD timeout -k 10 $(budget ${CONCAT_SECONDS:-200}) \
          python "$ROOT/benchmarks/bench_concat_conv.py" --json "$out/$name.json") 2>&1
        rc=$((rc | $?))
      done ;;
    bench-inference)
      timeout -k 10 $(budget ${INFERENCE_SECONDS:-150}) python -m msdc_ext bench --inference ${INFERENCE_ARGS:-} > "$OUT/inference.jsonl" 2>"$LOG_DIR/inference.log"
      rc=$?; cat "$OUT/inference.jsonl" ;;
    summary)
      python benchmarks/summarize_gpu_run.py "$OUT"; rc=$? ;;
    profile)
      timeout -k 10 $(budget ${PROFILE_SECONDS:-240}) python benchmarks/profile_step.py ${PROFILE_ARGS:-} \
        --json "$OUT/profile.json" 2>&1 | grep -v "^USDT" | tee "$LOG_DIR/profile.log"
      rc=${PIPESTATUS[0]} ;;
    train)
      TRAIN_SECONDS=$(( $(budget 1000) - 90 )) timeout -k 10 $(budget 1000) bash benchmarks/gpu_train.sh 2>&1 \
        | tee "$LOG_DIR/train.log" | tail -30
      rc=${PIPESTATUS[0]} ;;
    *) echo "unknown step $step"; rc=2 ;;
  esac
  if [ "$rc" = behind ]; then note "$step started behind the next steps"; else note "$step rc=$rc ($((SECONDS - start)) s)"; fi
  pack
done
settle
printf '%s\n' "${summary[@]}"
pack
[ -z "${pack_logs:-}" ] || rm -rf "$LOG_DIR"  # the temporary folder: its logs are in $OUT/logs.tar.gz
