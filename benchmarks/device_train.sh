#!/usr/bin/env bash
# One time-boxed leg of an MSDC-Net training run on the device machine, resumable across calls:
# starts from runs/device/checkpoint.pt when it is carried in, else imports the state a previous
# call exported (runs/device_state, carried in); trains for TRAIN_SECONDS, exports the state under
# $OUT/state (files <= 16 MiB) and evaluates the weights on the held-out synthetic validation
# pairs (seed 1; training renders from seed 0).
#   MODEL_ARGS: the model, data and lr-schedule options (default: the bundled compact run's, at the
#   paper's 256x512 crops, with its decay to lr 1e-4 from step 11,038); they must match the run being resumed.
set -uo pipefail
OUT=${OUT:-/tmp/msdc_out}
run=runs/device
MODEL_ARGS=${MODEL_ARGS:-"--model compact --max-disp 96 --crop 256 512 --lr-milestones 11038 --lr-decay 0.1"}
if [ -f runs/device_state/rest.pt ] && [ ! -f $run/checkpoint.pt ]; then
  python benchmarks/training_state.py import runs/device_state $run/checkpoint.pt || exit 1
fi
# through torchrun with one process: the DDP launch path (issue 7) on the one GPU this kind has
# (the defaults come first, so MODEL_ARGS can override the batch size)
torchrun --standalone --nproc_per_node=1 -m msdc_ext train --batch-size 8 $MODEL_ARGS --out-dir $run --resume auto \
  --time-limit "${TRAIN_SECONDS:-300}" --steps 100000 --amp bf16 --workers 14 --log-every 100 \
  --eval-every 100000 --checkpoint-every 500 --val-size 0 --no-progress --no-tensorboard
python benchmarks/training_state.py export $run/checkpoint.pt "$OUT/state"
python -m msdc_ext eval --checkpoint "$OUT/state/weights.pt" --device cuda --amp bf16 --height 128 --width 256 --limit 64
