"""MSDC-Net training throughput: samples/s and peak memory of one training step (B=8, 256x512,
D=192 by default) for
  (a) reference ops, fp32, eager;   (b) ext ops, fp32, eager;   (c) ext ops, bf16 autocast;
  (d) ext ops, bf16, torch.compile of the model (the fastest path so far);
  (e)-(j) one change each against (d): the fused stem (concat_volume_conv3d), channels_last_3d in the 3D
  module, fused Adam, Inductor's max-autotune, CUDA graphs (reduce-overhead), twice the batch;
  (k) (e), (f) and (g) together, (l) that with CUDA graphs, and (m) (k) with the 2D module in channels_last;
plus the forward+backward time of the cost volume and the disparity head alone, to give their
share of a step. The JSON is rewritten after every row, so a run cut short keeps what it measured.

    python benchmarks/bench_train.py --json $OUT/train_cuda.json
    python benchmarks/bench_train.py --configs de --json $OUT/train_cuda.json   # (d) and one candidate
"""
import argparse
import json
import time

import torch

from msdc_ext.benchmark import STEP_CONFIGS, op_share, step_arguments, train_step_throughput


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    step_arguments(parser)
    parser.add_argument("--configs", default="abcdefghijklm", help="which of the configs a-m to run")
    parser.add_argument("--small", action="store_true", help="the small model (a CPU smoke run)")
    parser.add_argument("--json")
    args = parser.parse_args()
    known = "".join(name for name, *_ in STEP_CONFIGS)
    if not args.configs or set(args.configs) - set(known):
        parser.error(f"--configs must name some of {known}, got {args.configs!r}")
    device = torch.device(args.device)
    env = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "torch": torch.__version__, "date": time.strftime("%Y-%m-%d"), "batch": args.batch,
           "size": [args.height, args.width]}
    report = {"env": env, "steps": [], "op_share": {}}

    def save():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)

    print("# " + ", ".join(f"{k}={v}" for k, v in env.items()), flush=True)
    print(f"{'cfg':<4}{'what':<42}{'batch':>6}{'ms/step':>9}{'samples/s':>11}{'peak GB':>9}{'first s':>9}")
    for name, label, options in STEP_CONFIGS:
        if name not in args.configs:
            continue
        options = dict(options)
        batch = args.batch * options.pop("batch_scale", 1)
        try:
            row = train_step_throughput(device, batch, args.height, args.width, 192 if not args.small else 32,
                                        steps=args.steps, small=args.small, **options)
        except torch.OutOfMemoryError as error:
            row = {"error": f"out of memory: {error}"[:200]}
        except Exception as error:  # a compile failure is a result to report, not a crash
            row = {"error": repr(error)[:300]}
        row.update(config=name, label=label)
        report["steps"].append(row)
        save()
        if "error" in row:
            print(f"{name:<4}{label:<42} {row['error']}", flush=True)
        else:
            peak = row.get("peak_memory_gb", float("nan"))
            print(f"{name:<4}{label:<42}{batch:>6}{row['step_ms']:9.1f}{row['samples_per_s']:11.2f}{peak:9.2f}"
                  + (f"{row['first_step_s']:9.1f}" if row["first_step_s"] is not None else f"{'-':>9}"), flush=True)
        if device.type == "cuda":
            torch.cuda.empty_cache()
    if not args.small:
        for label, ops_impl, dtype in (("reference_fp32", "reference", torch.float32),
                                       ("ext_fp32", "ext", torch.float32), ("ext_bf16", "ext", torch.bfloat16)):
            report["op_share"][label] = op_share(device, args.batch, args.height, args.width, 192, ops_impl, dtype)
            print(f"op times {label}: " + ", ".join(f"{k} {v:.2f}" for k, v in report["op_share"][label].items()),
                  flush=True)
        save()


if __name__ == "__main__":
    main()
