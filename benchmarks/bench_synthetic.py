"""Pairs per second of the procedural stereo generator, in-process and through a DataLoader.

    python benchmarks/bench_synthetic.py --pairs 24 --workers 0 2 --json out.json
"""
import argparse
import json
import os
import time

import torch
from torch.utils.data import DataLoader

from msdc_ext.data.datasets import Synthetic
from msdc_ext.data.synthetic import SyntheticConfig


def pairs_per_second(workers, pairs, config):
    dataset = Synthetic(pairs, config, seed=123)
    loader = DataLoader(dataset, batch_size=1, num_workers=workers, persistent_workers=False)
    start = time.perf_counter()
    for _ in loader:
        pass
    return pairs / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pairs", type=int, default=24)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--max-disp", type=int, default=192)
    parser.add_argument("--workers", type=int, nargs="*", default=[0, 2])
    parser.add_argument("--json")
    args = parser.parse_args()
    config = SyntheticConfig(height=args.height, width=args.width, max_disp=args.max_disp)
    Synthetic(1, config)[0]  # load the natural textures once
    rows = []
    for workers in args.workers:
        torch.set_num_threads(1 if workers else torch.get_num_threads())
        rate = pairs_per_second(workers, args.pairs, config)
        rows.append({"workers": workers, "pairs_per_s": rate, "size": f"{args.height}x{args.width}",
                     "cpus": os.cpu_count()})
        print(f"{args.width}x{args.height}, max_disp {args.max_disp}, workers={workers}: {rate:.1f} pairs/s",
              flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)


if __name__ == "__main__":
    main()
