#!/usr/bin/env bash
# One time-boxed leg of an MSDC-Net training run on a GPU, for machines that are lent for minutes
# and pass files back only up to a size:
#   1. joins the parts in STATE_IN (written by tools/checkpoint_split.py on the last leg) into
#      RUN/checkpoint.pt, unless that file is there already;
#   2. trains for TRAIN_SECONDS (--resume auto: the same step, data and RNG state as an
#      uninterrupted run);
#   3. splits the checkpoint into parts under STATE_OUT, byte for byte, for the next leg, and exports its
#      weights (the average, where the run keeps one) in fp16 to WEIGHTS_OUT (default $OUT/weights_fp16.pt);
#   4. evaluates the weights (in fp16, eager: a compile would cost more than these few pairs) on the held-out
#      synthetic pairs (all pixels, then the visible ones; both also in $OUT/heldout.txt) and, unless DEMO=0, on
#      the Middlebury Motorcycle pair (read only: DEMO=0 on every leg but the last of a series, so that it is
#      read once; nothing is tuned or picked on it).
#   RUN_ARGS: the network, data and schedule; they must be the same on every leg of a run.
#   DATA_DEVICE: cpu (the default: WORKERS DataLoader workers render the pairs, which keeps pace with the step on
#   a 16-core host) or cuda (rendered on the GPU between the steps, after minutes of compiling the renderer).
#   STEPS: the run's --steps (default 1000000: legs end by TRAIN_SECONDS); a cosine schedule spans it.
#   EVAL_ARGS: more eval options, e.g. "--seed 0" to score a network on seed 0's held-out pairs.
#   usage: STATE_IN=runs/gpu_state STATE_OUT=$OUT/state bash benchmarks/gpu_train.sh
set -uo pipefail
OUT=${OUT:-runs/gpu_train}
RUN=${RUN:-runs/gpu}
STATE_IN=${STATE_IN:-runs/gpu_state}
STATE_OUT=${STATE_OUT:-$OUT/state}
RUN_ARGS=${RUN_ARGS:-"--model paper --max-disp 192 --crop 256 512 --batch-size 8 --amp bf16 --compile"}
mkdir -p "$OUT"
if [ -f "$STATE_IN/manifest.json" ] && [ ! -f "$RUN/checkpoint.pt" ]; then
  python tools/checkpoint_split.py join "$STATE_IN" "$RUN/checkpoint.pt" || exit 1
fi
python -m msdc_ext train $RUN_ARGS --out-dir "$RUN" --resume auto --time-limit "${TRAIN_SECONDS:-300}" \
  --steps "${STEPS:-1000000}" --data-device "${DATA_DEVICE:-cpu}" --workers "${WORKERS:-14}" --log-every 100 --eval-every 1000000 \
  --checkpoint-every 1000 --val-size 0 --no-progress --no-tensorboard
rc=$?
python tools/checkpoint_split.py split "$RUN/checkpoint.pt" "$STATE_OUT" || exit 1
python -c "import sys; from msdc_ext.checkpoint import export_weights; export_weights(*sys.argv[1:])" \
  "$RUN/checkpoint.pt" "${WEIGHTS_OUT:-$OUT/weights_fp16.pt}" || exit 1
cp "$RUN/metrics.jsonl" "$OUT/metrics.jsonl"
: > "$OUT/heldout.txt"
for occluded in occ noc; do  # every labelled pixel, then those visible in both views
  python -m msdc_ext eval --checkpoint "$RUN/checkpoint.pt" --no-progress --limit "${EVAL_PAIRS:-64}" \
    --occluded $occluded --no-compile ${EVAL_ARGS:-} | tee -a "$OUT/heldout.txt"
done
if [ "${DEMO:-1}" != 0 ]; then
  python -m msdc_ext demo --checkpoint "$RUN/checkpoint.pt" --out "${DEMO_OUT:-$RUN/demo}" --no-legend
fi
exit $rc
