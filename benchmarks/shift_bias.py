"""Where a network's sub-pixel bias comes from: the shift test on textures of one spatial frequency, the disparity
head alone on synthetic costs, the generator's sampling, and the error on the network's own held-out pairs.

1. Texture frequency: `eval --shift-test`'s measurement (median of pred - d over the interior of a pure
   horizontal shift) on --images band-limited noise images (data.datasets.band_limited_noise) at each of
   --frequencies cycles/px, pooled and per image. A bias that changes with the frequency at a fixed d, by more
   than its spread over the images, comes from the matching, not the head.
2. The head alone: upsample_soft_argmin (trilinear upsampling of the 1/4-resolution cost by 4, then
   soft-argmin) on a quadratic cost a * (k - k0)^2 over 48 quarter-resolution bins, with k0 placed so that the
   head's grid gives d (bin k is d = 4k + 1.5 under align_corners=False), for each sharpness a. Any error is
   the head's own.
3. The generator's sampling: each view samples its textures at the pixel centres (a point sample of the
   continuous texture). For the background layer of --scenes scenes, the RMS difference between that and the
   mean of 4x4 samples over the pixel (a box filter, as a sensor integrates), over the texture's contrast, in the
   left view and in the right view: aliasing if large, and one view blurred more than the other if they differ.
4. The training textures: the network on --held-out of its own held-out synthetic pairs (as `eval` picks them),
   the signed error pred - gt over the labelled pixels within --near px of the truth, by gt mod 4 in half-pixel
   bins centred on 0, 0.5, ..., 3.5. A pattern there as on the photographs is the head's on any texture; none there
   means the network reads the sub-pixel position right on the textures it trained on.

    python benchmarks/shift_bias.py --json shift_bias.json        # the shipped paper weights, on the CPU
    python benchmarks/shift_bias.py --parts synthetic --json synthetic.json
"""
import argparse
import json
import os
import statistics
import time

import torch

import msdc_ext
from msdc_ext.arguments import POSITIVE_INT, positive_float
from msdc_ext.data.datasets import band_limited_noise, held_out_seed, make_dataset
from msdc_ext.data.synthetic import SyntheticConfig, _make_layers
from msdc_ext.inference import BUNDLED_WEIGHTS, load_network, predict_disparity, shift_test
from msdc_ext.metrics import labelled_mask

DISPARITIES = (2, 3, 4, 5, 6, 7, 8, 9, 20, 21, 22, 23, 48.5, 90)
PARTS = ("head", "sampling", "texture", "synthetic")
HEAD_DISPARITIES = tuple(1.5 + 0.25 * i for i in range(31))  # 1.5 to 9 px: the range's start and two periods


def head_error(sharpness, d, bins=48):
    """pred - d of upsample_soft_argmin on a quadratic cost whose minimum lies at d on the head's grid."""
    k = torch.arange(bins, dtype=torch.float64)
    cost = sharpness * (k - (d - 1.5) / 4).square()
    pred = msdc_ext.upsample_soft_argmin(cost.view(1, bins, 1, 1).expand(1, bins, 2, 2).contiguous(), 4)
    return pred.mean().item() - d


def point_against_box(seed, height=64, width=256, supersampling=4):
    """(texture scale, left-view and right-view RMS of point - box samples over the texture's contrast) for the
    background layer of scene `seed`, without the view effects (photometric off)."""
    layer = _make_layers(torch.Generator().manual_seed(seed), SyntheticConfig(height, width, photometric=False))[0]
    y, x = (t.flatten() for t in torch.meshgrid(torch.arange(height, dtype=torch.float32),
                                                  torch.arange(width, dtype=torch.float32), indexing="ij"))
    offsets = [(i + 0.5) / supersampling - 0.5 for i in range(supersampling)]
    ratios = []
    for to_surface in (lambda x, y: x, layer.source_x):  # the left view's pixels, then the right view's
        point = layer.colour(to_surface(x, y), y)
        box = sum(layer.colour(to_surface(x + dx, y + dy), y + dy) for dx in offsets for dy in offsets)
        box = box / supersampling**2
        ratios.append(((point - box).square().mean().sqrt() / box.std().clamp_min(1e-6)).item())
    return layer.tex_scale, *ratios


def by_phase(errors, gt, bins=8):
    """{"centre", "median", "mean", "pixels"} of the signed `errors` by gt mod 4 (the cost's bins are 4 px apart) in
    `bins` bins centred on 0, 4 / bins, ...."""
    phases = ((gt + 2 / bins) % 4 * bins / 4).long().clamp_max(bins - 1)
    rows = [errors[phases == b].double() for b in range(bins)]
    return {"centre": [4 * b / bins for b in range(bins)], "median": [r.median().item() for r in rows],
            "mean": [r.mean().item() for r in rows], "pixels": [r.numel() for r in rows]}


def held_out_pairs(trained_seeds, pairs, max_disp):
    """(seed, dataset): the first `pairs` held-out synthetic pairs, at eval's 768x384, that `eval` picks for a
    network trained on the pairs of `trained_seeds`."""
    seed = held_out_seed(trained_seeds)
    return seed, make_dataset("synthetic", split="val", seed=seed, size=pairs,
                              synthetic=SyntheticConfig(height=384, width=768, max_disp=max_disp))


def near_pixels(pred, gt, valid, max_disp, near):
    """The labelled pixels (metrics.labelled_mask) where `pred` is within `near` px of the truth."""
    return labelled_mask(gt, max_disp, valid) & ((pred - gt).abs() < near)


def held_out_by_phase(model, max_disp, trained_seeds, pairs, near):
    """by_phase of `model`'s signed error on the first `pairs` held-out pairs (held_out_pairs), over the pixels of
    near_pixels, and the pairs' seed."""
    seed, dataset = held_out_pairs(trained_seeds, pairs, max_disp)
    errors, truths = [], []
    for index in range(pairs):
        left, right, gt, valid = dataset[index]
        pred = predict_disparity(model, left[None], right[None])[0]
        error, keep = pred - gt, near_pixels(pred, gt, valid, max_disp, near)
        errors.append(error[keep])
        truths.append(gt[keep])
    return {"seed": seed, **by_phase(torch.cat(errors), torch.cat(truths))}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=BUNDLED_WEIGHTS["paper"])
    parser.add_argument("--frequencies", type=float, nargs="+", default=[0.03, 0.08, 0.15, 0.25, 0.35])
    parser.add_argument("--disparities", type=float, nargs="+", default=list(DISPARITIES))
    parser.add_argument("--sharpness", type=float, nargs="+", default=[2.0, 8.0, 32.0])
    parser.add_argument("--size", type=int, nargs=2, default=[256, 512], metavar=("H", "W"))
    parser.add_argument("--images", type=POSITIVE_INT, default=3,
                        help="noise images (seeds) per frequency: the median pools them, the range spans theirs")
    parser.add_argument("--scenes", type=POSITIVE_INT, default=40, help="scenes whose sampling part 3 measures")
    parser.add_argument("--held-out", type=POSITIVE_INT, default=16, help="held-out synthetic pairs of part 4")
    parser.add_argument("--near", type=positive_float, default=2.0,
                        help="px: part 4 keeps the pixels this close to the truth")
    parser.add_argument("--parts", nargs="+", default=list(PARTS), choices=PARTS, help="which parts to run")
    parser.add_argument("--threads", type=POSITIVE_INT, default=None)
    parser.add_argument("--json")
    args = parser.parse_args()
    for frequency in args.frequencies:  # a bad one fails here, before the parts that come first
        try:
            band_limited_noise(frequency, *args.size)
        except ValueError as error:
            parser.error(f"--frequencies: {error}")
    if args.threads:
        torch.set_num_threads(args.threads)
    results = []
    if "head" in args.parts:
        for a in args.sharpness:
            errors = [head_error(a, d) for d in HEAD_DISPARITIES]
            results.append({"part": "head", "sharpness": a, "d": list(HEAD_DISPARITIES), "error": errors})
            print(f"head, a = {a:g}: error {min(errors):+.3f} to {max(errors):+.3f} px over d = 1.5-9 px", flush=True)
    if "sampling" in args.parts:
        sampling = [point_against_box(seed) for seed in range(args.scenes)]
        results.append({"part": "sampling", "scenes": args.scenes, "tex_scale": [r[0] for r in sampling],
                        "left": [r[1] for r in sampling], "right": [r[2] for r in sampling]})
        print(f"point against 4x4 box samples, RMS over contrast, median of {args.scenes} backgrounds: left "
              f"{statistics.median(r[1] for r in sampling):.4f}, right "
              f"{statistics.median(r[2] for r in sampling):.4f}", flush=True)
    if {"texture", "synthetic"} & set(args.parts):
        model, config, trained_seeds = load_network(args.checkpoint, "cpu")
    for frequency in args.frequencies if "texture" in args.parts else ():
        images = {f"seed {seed}": band_limited_noise(frequency, *args.size, seed=seed) for seed in range(args.images)}
        rows = shift_test(model, "cpu", disparities=args.disparities, images=images)
        per_image = [[r["photographs"][name]["median"] for r in rows] for name in images]
        results.append({"part": "texture", "frequency": frequency, "d": [r["d"] for r in rows],
                        "median": [r["median"] for r in rows], "bad_1": [r["bad_1"] for r in rows],
                        "median_per_image": per_image})
        print(f"noise at {frequency:g} cycles/px: median " + " ".join(f"{r['d']:g}:{r['median']:+.3f}" for r in rows),
              flush=True)
    if "synthetic" in args.parts:
        row = held_out_by_phase(model, config["max_disp"], trained_seeds, args.held_out, args.near)
        results.append({"part": "synthetic", "pairs": args.held_out, "near": args.near, **row})
        print("held-out synthetic pairs, median by gt mod 4: " +
              " ".join(f"{c:g}:{m:+.3f}" for c, m in zip(row["centre"], row["median"])), flush=True)
    if args.json:
        env = {"torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "checkpoint": os.path.relpath(args.checkpoint)}
        if "texture" in args.parts:
            env["size"] = args.size  # the noise images'
        with open(args.json, "w") as f:
            json.dump({"env": env, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
