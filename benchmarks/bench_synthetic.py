"""Pairs per second of the synthetic training stream as `train` consumes it: rendered at the crop
size, augmented, batched and prefetched by the same DataLoader, for each number of workers; and, with
--render-batches, the stream rendered and augmented on a GPU in the training process (train's
--data-device cuda) for each batch size, its scenes drawn by --draw-workers DataLoader workers, with the layers'
passes eager and fused (compiled, train's default on CUDA).

    python benchmarks/bench_synthetic.py --workers 0 2 --json out.json
    python benchmarks/bench_synthetic.py --workers 14 --batches 100    # a GPU host's training workers
    python benchmarks/bench_synthetic.py --workers --render-batches 8 32 128 --json gpu.json   # the GPU renderer
    python benchmarks/bench_synthetic.py --workers --render-batches 64 --profile   # where its time goes

Set beside `bench_train.py`'s samples/s of the step, it says whether the renderer or the step sets
a run's pace. The first 2 x workers batches (at least one) are not timed: the workers' start-up, the
natural textures' loading and the batches they render ahead before the clock starts. Batches are
pinned where CUDA is available, as in training.
"""
import argparse
import cProfile
import json
import os
import pstats
import time

import torch

from msdc_ext.arguments import MULTIPLE_OF_32, NON_NEGATIVE_INT, POSITIVE_INT
from msdc_ext.config import TrainConfig
from msdc_ext.train import device_batches, training_datasets, training_loader


def device_pairs_per_second(config, batches, device, fused):
    """The GPU stream: render_scenes and the batched augmentation in this process, a batch of config's at a time
    (train renders device_batches' RENDER_AHEAD_PAIRS at a time: time that batch size for its pace)."""
    train_set, _ = training_datasets(config)
    stream = device_batches(train_set, config, 0, device, fused=fused, ahead=config.batch_size)
    for _ in range(2):  # the natural textures' loading, the compilation, the kernels' first launches
        next(stream)
    torch.cuda.synchronize(device)
    start = time.perf_counter()
    for _ in range(batches):
        next(stream)
    torch.cuda.synchronize(device)
    return batches * config.batch_size / (time.perf_counter() - start)


def profile_device_stream(config, batches, device):
    """Where the GPU stream's time goes: the Python functions by their own CPU time, then the ops by GPU time."""
    train_set, _ = training_datasets(config)
    stream = device_batches(train_set, config, 0, device, ahead=config.batch_size)
    next(stream)
    python = cProfile.Profile()
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU,
                                            torch.profiler.ProfilerActivity.CUDA]) as ops:
        python.enable()
        for _ in range(batches):
            next(stream)
        torch.cuda.synchronize(device)
        python.disable()
    pstats.Stats(python).sort_stats("tottime").print_stats(15)
    print(ops.key_averages().table(sort_by="self_cuda_time_total", row_limit=15), flush=True)


def pairs_per_second(config, batches):
    train_set, _ = training_datasets(config)
    batch_iterator = iter(training_loader(train_set, config, pin_memory=torch.cuda.is_available()))
    for _ in range(max(1, 2 * config.workers)):  # start-up, and the batches the workers render ahead
        next(batch_iterator)
    start = time.perf_counter()
    for _ in range(batches):
        next(batch_iterator)
    return batches * config.batch_size / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--crop", type=MULTIPLE_OF_32, nargs=2, default=[256, 512], metavar=("H", "W"))
    parser.add_argument("--max-disp", type=MULTIPLE_OF_32, default=192)
    parser.add_argument("--batch-size", type=POSITIVE_INT, default=8)
    parser.add_argument("--batches", type=POSITIVE_INT, default=6, help="timed batches for each worker count")
    parser.add_argument("--workers", type=NON_NEGATIVE_INT, nargs="*", default=[0, 2])
    parser.add_argument("--render-batches", type=POSITIVE_INT, nargs="*", default=[],
                        help="batch sizes of the GPU stream to time (needs CUDA)")
    parser.add_argument("--draw-workers", type=NON_NEGATIVE_INT, default=14,
                        help="DataLoader workers that draw the GPU stream's scenes (as benchmarks/gpu_train.sh)")
    parser.add_argument("--profile", action="store_true",
                        help="then profile 2 batches of the GPU stream at the last of --render-batches")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.render_batches and not torch.cuda.is_available():
        parser.error("--render-batches: the GPU stream needs CUDA")
    torch.set_num_threads(1)  # one thread a worker, as in training; the in-process row renders on one too
    rows = []
    for workers in args.workers:
        config = TrainConfig(crop=tuple(args.crop), max_disp=args.max_disp, batch_size=args.batch_size,
                             workers=workers, val_size=0)
        rate = pairs_per_second(config, args.batches)
        rows.append({"workers": workers, "batch": args.batch_size, "size": f"{args.crop[0]}x{args.crop[1]}",
                     "max_disp": args.max_disp, "pairs_per_s": rate, "cpus": os.cpu_count()})
        print(f"{args.crop[1]}x{args.crop[0]}, max_disp {args.max_disp}, batch {args.batch_size}, "
              f"workers={workers}: {rate:.1f} pairs/s", flush=True)
    for batch in args.render_batches:
        config = TrainConfig(crop=tuple(args.crop), max_disp=args.max_disp, batch_size=batch, val_size=0,
                             workers=args.draw_workers)
        for fused in (False, True):
            rate = device_pairs_per_second(config, args.batches, torch.device("cuda"), fused)
            rows.append({"device": torch.cuda.get_device_name(), "batch": batch,
                         "size": f"{args.crop[0]}x{args.crop[1]}", "max_disp": args.max_disp, "pairs_per_s": rate,
                         "draw_workers": args.draw_workers, "fused": fused})
            print(f"{args.crop[1]}x{args.crop[0]}, max_disp {args.max_disp}, batch {batch} on "
                  f"{torch.cuda.get_device_name()}{', fused' if fused else ''}: {rate:.1f} pairs/s", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    if args.profile and args.render_batches:
        config = TrainConfig(crop=tuple(args.crop), max_disp=args.max_disp, batch_size=args.render_batches[-1],
                             val_size=0, workers=args.draw_workers)
        profile_device_stream(config, 2, torch.device("cuda"))


if __name__ == "__main__":
    main()
