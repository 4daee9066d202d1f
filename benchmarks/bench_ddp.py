"""MSDC-Net data-parallel scaling: `torchrun --nproc_per_node=N -m msdc_ext train` for each N, with the
same per-process batch and a fixed number of steps, then one process with the global batch of the
largest N, to check that its loss curve matches the data-parallel one.

Reports per N: samples/s (after the warm-up window), scaling efficiency per process against N=1,
peak memory per GPU, and the mean relative gap between the loss curves.

    python benchmarks/bench_ddp.py --nprocs 1 2 4 8 --json $OUT/ddp.json            # GPUs, NCCL
    python benchmarks/bench_ddp.py --device cpu --nprocs 1 2 --model small --steps 20 # gloo smoke run
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile
import time


def run_training(nproc, batch, args, out_dir):
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "msdc_ext", "train", "--model", args.model, "--max-disp", str(args.max_disp),
               "--crop", str(args.height), str(args.width), "--batch-size", str(batch), "--steps", str(args.steps),
               "--log-every", str(args.log_every), "--eval-every", "1000000", "--checkpoint-every", "1000000",
               "--val-size", "0", "--workers", str(args.workers), "--amp", args.amp, "--no-photometric",
               "--no-progress", "--no-tensorboard", "--out-dir", out_dir]
    if args.device:
        command += ["--device", args.device]
    if args.sync_bn:
        command.append("--sync-bn")
    env = {**os.environ, "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1" if args.device == "cpu" else "4")}
    done = subprocess.run(command, capture_output=True, text=True, env=env)
    if done.returncode != 0:
        raise RuntimeError(f"torchrun with {nproc} processes failed:\n{done.stderr[-4000:]}")
    with open(os.path.join(out_dir, "metrics.jsonl")) as f:
        return [row for row in map(json.loads, f) if row["kind"] == "train"]


def summarize(rows):
    """samples/s over the windows after the first (cuDNN autotuning and worker start-up), peak memory."""
    timed = rows[1:] or rows
    return {"samples_per_s": sum(r["samples_per_s"] for r in timed) / len(timed),
            "peak_memory_gb": max((r.get("peak_memory_gb", 0.0) for r in rows), default=0.0),
            "loss": [r["loss"] for r in rows]}


def curve_gap(a, b):
    return sum(abs(x - y) / max(abs(y), 1e-12) for x, y in zip(a, b)) / min(len(a), len(b))


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--nprocs", type=int, nargs="+", default=[1, 2, 4])
    parser.add_argument("--batch", type=int, default=8, help="per process")
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--log-every", type=int, default=20)
    parser.add_argument("--model", default="paper")
    parser.add_argument("--max-disp", type=int, default=192)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--amp", default="bf16")
    parser.add_argument("--workers", type=int, default=4, help="data workers per process")
    parser.add_argument("--sync-bn", action="store_true")
    parser.add_argument("--device", default="", help="cpu for a gloo run; default: one GPU per process")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.steps < 2 * args.log_every:
        parser.error("--steps must cover at least two --log-every windows (the first is warm-up)")

    report = {"args": vars(args), "date": time.strftime("%Y-%m-%d"), "runs": []}
    with tempfile.TemporaryDirectory() as scratch:
        for nproc in args.nprocs:
            rows = run_training(nproc, args.batch, args, os.path.join(scratch, f"n{nproc}"))
            report["runs"].append({"nproc": nproc, "global_batch": nproc * args.batch, **summarize(rows)})
        widest = max(args.nprocs)
        single = summarize(run_training(1, widest * args.batch, args, os.path.join(scratch, "single")))
    base = next((r for r in report["runs"] if r["nproc"] == 1), None)
    print(f"{'N':>3}{'global batch':>14}{'samples/s':>11}{'per proc':>10}{'efficiency':>12}{'peak GB':>9}")
    for r in report["runs"]:
        r["efficiency"] = r["samples_per_s"] / (r["nproc"] * base["samples_per_s"]) if base else None
        efficiency = f"{100 * r['efficiency']:11.1f}%" if base else f"{'-':>12}"
        print(f"{r['nproc']:3d}{r['global_batch']:14d}{r['samples_per_s']:11.2f}{r['samples_per_s'] / r['nproc']:10.2f}"
              f"{efficiency}{r['peak_memory_gb']:9.2f}")
    widest_run = next(r for r in report["runs"] if r["nproc"] == widest)
    report["single_process_same_global_batch"] = single
    report["loss_curve_gap"] = curve_gap(widest_run["loss"], single["loss"])
    print(f"loss curve, N={widest} x batch {args.batch} against 1 x batch {widest * args.batch}: "
          f"mean relative gap {100 * report['loss_curve_gap']:.2f}% over {len(single['loss'])} windows")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
