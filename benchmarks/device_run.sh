#!/usr/bin/env bash
# Everything the GPU machine is for, in one call: build once for sm_90, run the whole test
# suite (CUDA included), compute-sanitizer memcheck and racecheck over the CUDA op tests, then
# the GPU microbenchmarks. Logs and JSON go under $OUT; a summary prints last.
#   usage (on the device machine): bash benchmarks/device_run.sh [build] [test|test-cuda] [bench] [bench-ab]
#                                  [sanitize] [timing] [ncu] [bench-train] [train]
# bench-ab times this tree's ops against copies of other commits: AB_BASE names their folders (default
# ab_base; ab_* folders are git-ignored: make one with `mkdir ab_base && git archive main | tar -x -C ab_base`
# and pass it in the device call's carry); the build step builds them too, beside this tree. timing and
# ncu split gwc_volume's time (bench_gwc_timing.py) on this tree and on each AB_BASE tree.
set -uo pipefail
OUT=${OUT:-/tmp/msdc_out}
mkdir -p "$OUT"
# The in-place build is imported from the repo root (benchmarks/ scripts need it on the path).
export PYTHONUNBUFFERED=1 PYTHONPATH=$PWD TORCH_CUDA_ARCH_LIST=9.0 MAX_JOBS=${MAX_JOBS:-16}
steps=${*:-build test bench sanitize}
AB_BASE=${AB_BASE:-ab_base}
summary=()
note() { summary+=("$1"); echo "== $1"; }

{ nvidia-smi; python -c "import torch; print('torch', torch.__version__, 'cuda', torch.version.cuda)"; nvcc --version; } \
  > "$OUT/build.log" 2>&1
grep -E "H100|H200|torch|release" "$OUT/build.log"

# DEADLINE (seconds from the start, default 570) caps every step's timeout, so the summary and
# the files under $OUT always make it back from a call limited to 600 s.
DEADLINE=${DEADLINE:-570}
budget() { local left=$((DEADLINE - SECONDS)); echo $(( left < $1 ? left : $1 )); }
for step in $steps; do
  start=$SECONDS
  if [ "$(budget 1000)" -lt 20 ]; then note "$step skipped: deadline"; continue; fi
  case $step in
    build)
      bases=()
      for base in $AB_BASE; do [ -d "$base" ] && bases+=("$base"); done
      export MAX_JOBS=$(( (MAX_JOBS + ${#bases[@]}) / (1 + ${#bases[@]}) ))  # the jobs shared, side by side
      pids=()
      for base in "${bases[@]}"; do
        (cd "$base" && FORCE_CUDA=1 python setup.py build_ext --inplace > "$OUT/build_$base.log" 2>&1) &
        pids+=($!)
      done
      FORCE_CUDA=1 python setup.py build_ext --inplace >> "$OUT/build.log" 2>&1
      rc=$?; grep -E "msdc_ext:|error" "$OUT/build.log" | head -20
      for i in "${!pids[@]}"; do
        wait ${pids[$i]} || { tail -20 "$OUT/build_${bases[$i]}.log"; note "build of ${bases[$i]} FAILED"; }
      done
      [ $rc -ne 0 ] && { tail -40 "$OUT/build.log"; note "build FAILED"; break; } ;;
    test)
      # PYTEST_ARGS: e.g. "-n 6" (pytest-xdist is in the device image) to fit a short call
      timeout $(budget 240) python -m pytest -q -rs ${PYTEST_ARGS:-} tests > "$OUT/pytest.log" 2>&1
      rc=$?; tail -15 "$OUT/pytest.log" ;;
    test-cuda)  # only the tests that touch the GPU (TEST_SELECT: a pytest -k filter)
      timeout $(budget 200) python -m pytest -q -rs ${PYTEST_ARGS:-} -m cuda -k "${TEST_SELECT:-}" tests > "$OUT/pytest.log" 2>&1
      rc=$?; tail -15 "$OUT/pytest.log" ;;
    sanitize)
      # gradcheck and opcheck launch thousands of tiny kernels: too slow under the sanitizer.
      # SANITIZE_SELECT narrows the tests (pytest -k) for quick re-runs.
      select=${SANITIZE_SELECT:-"not compile and not reduce_overhead and not gradcheck and not opcheck"}
      for tool in memcheck racecheck; do
        timeout $(budget ${SANITIZE_SECONDS:-150}) compute-sanitizer --tool $tool --error-exitcode 3 python -m pytest -q -x -m cuda \
          -k "$select" tests/test_cost_volume.py tests/test_soft_argmin.py tests/test_gwc_volume.py \
          tests/test_upsample_soft_argmin.py tests/test_autocast.py \
          > "$OUT/sanitizer_$tool.log" 2>&1
        rc=$?; tail -4 "$OUT/sanitizer_$tool.log"; note "compute-sanitizer $tool rc=$rc ($((SECONDS - start)) s)"
      done ;;
    bench)  # BENCH_DTYPES narrows the dtypes, BENCH_SECONDS caps each, BENCH_ARGS adds options (--ops ...);
            # torch.compile baselines only in float32
      rc=0
      for dtype in ${BENCH_DTYPES:-float32 bfloat16}; do
        extra=$([ "$dtype" = float32 ] || echo "--no-compile --repeats 30")
        timeout $(budget ${BENCH_SECONDS:-300}) python benchmarks/bench_ops.py --device cuda --dtype $dtype $extra ${BENCH_ARGS:-} \
          --json "$OUT/ops_cuda_$dtype.json" 2>&1 | tee -a "$OUT/bench.log"
        rc=$((rc | $?))
      done ;;
    bench-ab)  # BENCH_ARGS as for bench (--ops ..., --dtype ...); AB_ROUNDS alternations of each base and this tree
      rc=0
      for base in $AB_BASE; do
        timeout $(budget ${BENCH_SECONDS:-300}) python benchmarks/bench_ab.py --base "$base" --rounds ${AB_ROUNDS:-2} \
          --device cuda ${BENCH_ARGS:-} --json "$OUT/ab_$base.json" 2>&1 | tee -a "$OUT/bench_ab.log"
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
        (cd "$tree" && PYTHONPATH=$PWD timeout $(budget 90) "${command[@]}") > "$OUT/${step}_$name.log" 2>&1
        tree_rc=$?; rc=$((rc | tree_rc))
        echo "-- $step $name rc=$tree_rc"; tail -12 "$OUT/${step}_$name.log"
      done ;;
    bench-train)
      timeout $(budget 300) python benchmarks/bench_train.py --json "$OUT/train_cuda.json" 2>&1
      rc=$? ;;
    train)  # resumes from runs/device_state (carried in) and trains until 70 s before the deadline
      TRAIN_SECONDS=$(( $(budget 1000) - 70 )) timeout $(budget 1000) bash benchmarks/device_train.sh 2>&1 | tail -30 | tee "$OUT/train.log"
      rc=$? ;;
    *) echo "unknown step $step"; rc=2 ;;
  esac
  note "$step rc=$rc ($((SECONDS - start)) s)"
done
printf '%s\n' "${summary[@]}"
