"""The shipped weights against classical stereo, side by side: MSDC-Net and OpenCV's SGBM (HH mode,
block 3, its holes filled as the KITTI devkit does) on the held-out synthetic pairs (768x384,
0-192 px, never trained on; scored on all pixels and on those visible in both views) and on the
Middlebury Motorcycle pair (evaluation only; its ground truth covers occluded pixels too, and a row of
its own scores the strip at the left edge whose match lies outside the right image, x < d).

Then the shift test of `eval --shift-test` (natural photographs that are no training texture, each paired with
itself shifted by d px): the network's median and mean signed error and >1 px per d, its sub-pixel bias.

Writes a Markdown table and JSON of EPE, bad-1/2/3/5, D1 and the per-band figures and the shift test, and one
picture: for Motorcycle and the first synthetic pair, the left image, the ground truth, ours,
SGBM and both error maps (turbo disparity, jet error capped at 5 px, black = no ground truth).

    python benchmarks/accuracy.py --out accuracy/                       # the default bundled weights
    python benchmarks/accuracy.py --checkpoint runs/paper/checkpoint.pt --limit 16 --out accuracy/
"""
import argparse
import json
import os
import time

import cv2
import numpy as np
import torch

from msdc_ext.arguments import MULTIPLE_OF_32, NON_NEGATIVE_INT, POSITIVE_INT
from msdc_ext.data import io
from msdc_ext.data.datasets import held_out_seed, make_dataset, motorcycle_pair
from msdc_ext.data.synthetic import SyntheticConfig
from msdc_ext.inference import (
    BUNDLED_WEIGHTS,
    DEFAULT_WEIGHTS,
    DISPARITY_BANDS,
    load_network,
    predict_disparity,
    shift_test,
)
from msdc_ext.metrics import PooledMetrics, fill_holes
from msdc_ext.runtime import resolve_amp, resolve_device


def sgbm(left, right, num_disparities):
    """OpenCV SGBM in its full 8-path mode (HH), block 3, on [3, H, W] tensors in [0, 1]; pixels it
    leaves invalid are filled along each row as the KITTI devkit does."""
    block = 3
    matcher = cv2.StereoSGBM_create(minDisparity=0, numDisparities=num_disparities, blockSize=block,
                                    P1=8 * 3 * block**2, P2=32 * 3 * block**2, disp12MaxDiff=1,
                                    uniquenessRatio=10, speckleWindowSize=100, speckleRange=2,
                                    mode=cv2.STEREO_SGBM_MODE_HH)

    def to_bgr8(image):
        return cv2.cvtColor((image.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR)

    raw = matcher.compute(to_bgr8(left), to_bgr8(right)).astype(np.float32) / 16.0
    filled, _ = fill_holes(raw, raw >= 0)
    return filled


def picture_row(left, gt, valid, ours, theirs, max_disp):
    colour = [io.colorize_disparity(d, max_disp, valid if d is gt else None) for d in (gt, ours, theirs)]
    errors = [io.colorize_error(d, gt, valid) for d in (ours, theirs)]
    image = cv2.cvtColor((left.permute(1, 2, 0).numpy() * 255).round().astype(np.uint8), cv2.COLOR_RGB2BGR)
    return np.concatenate([image, *colour, *errors], axis=1)


def held_out_pairs(seed, limit, synthetic):
    """The held-out synthetic pairs as (left, right, gt, labellings): every pixel with 0 < gt < max_disp
    (occluded and out-of-frame ones included, as Scene Flow's ground truth), and only those visible in
    both views."""
    every, visible = (make_dataset("synthetic", split="val", size=limit, seed=seed, synthetic=synthetic,
                                   occluded=occluded) for occluded in ("occ", "noc"))
    for index in range(limit):
        left, right, gt, valid = every[index]
        yield left, right, gt, {"all pixels": valid, "visible pixels": visible[index][3]}


def markdown(rows):
    lines = ["| data | method | EPE px | >1 px | >2 px | >3 px | >5 px | D1 | 0-48 EPE | 48-96 EPE | 96-192 EPE |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in rows:
        m = row["metrics"]
        bands = [f"{m[k]['epe']:.2f}" if k in m else "–" for k in ("band_0_48", "band_48_96", "band_96_192")]
        lines.append(f"| {row['data']} | {row['method']} | {m['epe']:.3f} | {m['bad_1']:.2f} % | {m['bad_2']:.2f} % | "
                     f"{m['bad_3']:.2f} % | {m['bad_5']:.2f} % | {m['d1_all']:.2f} % | " + " | ".join(bands) + " |")
    return "\n".join(lines)


def shift_markdown(rows):
    lines = ["| shift d px | median signed error px | mean signed error px | >1 px |", "|---:|---:|---:|---:|"]
    lines += [f"| {row['d']:g} | {row['median']:+.3f} | {row['mean']:+.3f} | {row['bad_1']:.2f} % |" for row in rows]
    return "\n".join(lines)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=BUNDLED_WEIGHTS[DEFAULT_WEIGHTS])
    parser.add_argument("--device", default="")
    parser.add_argument("--amp", default="auto")
    parser.add_argument("--limit", type=POSITIVE_INT, default=64, help="held-out synthetic pairs")
    parser.add_argument("--seed", type=NON_NEGATIVE_INT, default=None,
                        help="the training seed whose held-out synthetic pairs to score, as eval's (default: eval's)")
    parser.add_argument("--height", type=POSITIVE_INT, default=384)
    parser.add_argument("--width", type=POSITIVE_INT, default=768)
    parser.add_argument("--max-disp", type=MULTIPLE_OF_32, default=192, help="the synthetic range, and SGBM's there")
    parser.add_argument("--motorcycle-disparities", type=POSITIVE_INT, default=64,
                        help="SGBM's range on Motorcycle: its ground truth spans 7-60 px, rounded up to 16")
    parser.add_argument("--out", default="accuracy")
    args = parser.parse_args()
    device = resolve_device(args.device)
    amp = resolve_amp(args.amp, device, inference=True)
    model, config, trained_seeds = load_network(args.checkpoint, device)
    os.makedirs(args.out, exist_ok=True)
    left, right, gt, valid = motorcycle_pair()
    # its ground truth covers occluded pixels too, and the strip whose match lies left of the right image
    out_of_frame = valid * (torch.arange(gt.shape[1]) < gt)
    motorcycle = [(left, right, gt, {"": valid, "out of frame (x < d)": out_of_frame})]
    seed = held_out_seed(trained_seeds, args.seed)
    synthetic = SyntheticConfig(height=args.height, width=args.width, max_disp=args.max_disp)
    rows, pictures, seconds = [], [], {"ours": 0.0, "sgbm": 0.0}
    for data, pairs, sgbm_range, max_disp in (("Motorcycle 741x500", motorcycle, args.motorcycle_disparities, 192),
                                              (f"synthetic {args.width}x{args.height}, {args.limit} pairs",
                                               held_out_pairs(seed, args.limit, synthetic), args.max_disp,
                                               args.max_disp)):
        methods = (f"MSDC-Net ({config['model']}, max_disp {config['max_disp']})",
                   f"SGBM HH, block 3, {sgbm_range} disparities, filled")
        pooled = {}  # (labelling, 0 ours / 1 SGBM) -> PooledMetrics
        for index, (left, right, gt, labellings) in enumerate(pairs):
            start = time.perf_counter()
            pred = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu().numpy()
            seconds["ours"] += time.perf_counter() - start
            start = time.perf_counter()
            classical = sgbm(left, right, sgbm_range)
            seconds["sgbm"] += time.perf_counter() - start
            for label, valid in labellings.items():
                for method, disparity in enumerate((pred, classical)):
                    pooled.setdefault((label, method), PooledMetrics(max_disp, DISPARITY_BANDS)).update(disparity, gt,
                                                                                                         valid)
            if index == 0:
                valid = next(iter(labellings.values()))
                pictures.append(picture_row(left, gt.numpy(), valid.numpy() > 0, pred, classical, max_disp))
        for (label, method), metrics in pooled.items():
            rows.append({"data": f"{data}, {label}" if label else data,
                         "method": methods[method], "metrics": metrics.compute()})
        for line in markdown(rows[-len(pooled):]).splitlines()[2:]:
            print(line, flush=True)
    shifts = shift_test(model, device, amp)
    print(shift_markdown(shifts), flush=True)
    width = max(p.shape[1] for p in pictures)
    picture = np.concatenate([np.pad(p, ((0, 4), (0, width - p.shape[1]), (0, 0))) for p in pictures], axis=0)
    io.write_png(os.path.join(args.out, "accuracy.png"), picture)
    table = markdown(rows)
    with open(os.path.join(args.out, "accuracy.md"), "w") as f:
        f.write("Columns of accuracy.png: left, ground truth, MSDC-Net, SGBM, MSDC-Net error, SGBM error.\n\n"
                f"{table}\n\nMSDC-Net on shifted photographs (eval --shift-test):\n\n{shift_markdown(shifts)}\n")
    with open(os.path.join(args.out, "accuracy.json"), "w") as f:
        json.dump({"checkpoint": os.path.basename(args.checkpoint), "device": str(device), "amp": amp, "seed": seed,
                   "seconds": seconds, "rows": rows, "shift_test": shifts}, f, indent=1)
    print(table)


if __name__ == "__main__":
    main()
