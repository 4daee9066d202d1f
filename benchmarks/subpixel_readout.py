"""Does the network's 1/4-resolution cost hold the sub-pixel position that its head loses?

The head (upsample_soft_argmin) turns the cost into a disparity p. A small readout sees, at each pixel, p's position
within its bin and, by --evidence, the five cost bins around it (the cost interpolated to the pixel as the head
interpolates it, less its smallest value) and the two views compared around p, and adds a correction of at most 1 px
to p. It is fitted (L1, Adam) on pixels of the project's synthetic training pairs where p is within --near px of the
truth, with the network frozen, and scored against p alone:

- on `eval --shift-test`'s photographs at --shifts whole d, the median signed error: what a readout takes out of
  the error that repeats with d mod 4 beyond the phase-only control (--evidence phase) is what the cost (or the
  views) held and the head lost;
- on --held-out held-out synthetic pairs (the network's own, as `eval` picks them), EPE, >1 px and >3 px, and the
  signed error by gt mod 4 near the truth.

    python benchmarks/subpixel_readout.py --threads 2 --json readout.json     # and --evidence phase, cost+images
"""
import argparse
import json
import os
import time

import torch
import torch.nn.functional as F
from shift_bias import by_phase, held_out_pairs, near_pixels
from torch import nn

from msdc_ext.arguments import MULTIPLE_OF_32, NON_NEGATIVE_INT, POSITIVE_INT, positive_float
from msdc_ext.data.datasets import held_out_seed, make_dataset
from msdc_ext.data.synthetic import SyntheticConfig
from msdc_ext.inference import BUNDLED_WEIGHTS, load_network, shift_test
from msdc_ext.metrics import PooledMetrics

WINDOW = 2  # bins each side of the prediction's bin
IMAGE_OFFSETS = (-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5)  # px around p where image_features compares the views
EVIDENCE = ("phase", "cost", "cost+images")
SCALE = 4  # the cost's bins are 4 px apart; bin k is d = 4k + 1.5 on the head's align_corners=False grid


def network_with_cost(model, left, right):
    """(p [B, H, W], the cost [B, D/4, H/4, W/4] that the head made it from)."""
    captured = []
    regress = model._regress

    def capture_then_regress(cost):
        captured.append(cost)
        return regress(cost)

    model._regress = capture_then_regress
    try:
        with torch.no_grad():
            pred = model(left, right)
    finally:
        del model._regress
    return pred, captured[0]


def centre_bin(pred, bins):
    """(p's bin, p's place against it in bins) per pixel. The bin is kept WINDOW bins inside the cost, so the place
    lies within +-0.5 except for p under 7.5 px or past the last WINDOW bins' centres (183.5 px of 192)."""
    position = (pred - 1.5) / SCALE
    centre = position.round().clamp(WINDOW, bins - 1 - WINDOW).long()
    return centre, position - centre


def phase_features(phase):
    """[B, H, W, 3]: p's place in its bin, as it is and as one period's sine and cosine."""
    angle = 2 * torch.pi * phase
    return torch.stack([phase, angle.sin(), angle.cos()], -1)


def cost_features(pred, cost):
    """[B, H, W, 2 * WINDOW + 4] per pixel: the cost bins around p's bin, interpolated to the pixel and less their
    smallest, then phase_features."""
    full = F.interpolate(cost, size=pred.shape[-2:], mode="bilinear", align_corners=False)  # [B, D/4, H, W]
    centre, phase = centre_bin(pred, cost.shape[1])
    window = full.gather(1, centre[:, None] + torch.arange(-WINDOW, WINDOW + 1).view(1, -1, 1, 1))
    window = window - window.amin(1, keepdim=True)
    return torch.cat([window.permute(0, 2, 3, 1), phase_features(phase)], -1)


def blurred(image, sigma=1.0):
    """A separable Gaussian blur of [B, 3, H, W]: linear interpolation of the blurred image is then close to exact,
    so that the warps below do not favour whole-pixel positions."""
    radius = int(3 * sigma)
    taps = torch.exp(-0.5 * (torch.arange(-radius, radius + 1, dtype=image.dtype) / sigma).square())
    taps = (taps / taps.sum()).repeat(3, 1)
    image = F.conv2d(F.pad(image, (radius, radius, 0, 0), mode="replicate"), taps.view(3, 1, 1, -1), groups=3)
    return F.conv2d(F.pad(image, (0, 0, radius, radius), mode="replicate"), taps.view(3, 1, -1, 1), groups=3)


def image_features(pred, left, right, window=5):
    """[B, H, W, len(IMAGE_OFFSETS)] per pixel: the mean absolute difference over a window x window patch between the
    (blurred) left view and the right view warped to it at p + offset, over its mean across the offsets."""
    left, right = blurred(left), blurred(right)
    batch, _, height, width = left.shape
    x = torch.arange(width, dtype=pred.dtype).view(1, 1, -1).expand_as(pred)
    y = torch.arange(height, dtype=pred.dtype).view(1, -1, 1).expand_as(pred)
    costs = []
    for offset in IMAGE_OFFSETS:
        grid = torch.stack([2 * (x - pred - offset) / (width - 1) - 1, 2 * y / (height - 1) - 1], -1)
        warped = F.grid_sample(right, grid, mode="bilinear", padding_mode="border", align_corners=True)
        difference = (left - warped).abs().mean(1, keepdim=True)
        costs.append(F.avg_pool2d(difference, window, stride=1, padding=window // 2, count_include_pad=False))
    costs = torch.cat(costs, 1)
    return (costs / (costs.mean(1, keepdim=True) + 1e-3)).permute(0, 2, 3, 1)


def readout_features(pred, cost, left, right, evidence):
    """The readout's inputs for `evidence`: "phase" p's place in its bin alone (a correction by phase, the control
    for the others), "cost" cost_features, "cost+images" cost_features then image_features."""
    if evidence == "phase":
        return phase_features(centre_bin(pred, cost.shape[1])[1])
    if evidence == "cost":
        return cost_features(pred, cost)
    if evidence == "cost+images":
        return torch.cat([cost_features(pred, cost), image_features(pred, left, right)], -1)
    raise ValueError(f"evidence must be one of {', '.join(EVIDENCE)}, got {evidence!r}")


class Readout(nn.Module):
    """p plus a correction of at most 1 px from readout_features, by a two-hidden-layer MLP."""

    def __init__(self, features, hidden=64):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(features, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                                 nn.Linear(hidden, 1))

    def forward(self, pred, features):
        return pred + torch.tanh(self.net(features)[..., 0])


def training_samples(model, dataset, pairs, per_pair, near, max_disp, evidence, generator):
    """(features [N, F], p [N], truth [N]) at up to `per_pair` random labelled pixels of each pair where |p - truth|
    < near."""
    features, preds, truths = [], [], []
    for index in range(pairs):
        left, right, gt, valid = dataset[index]
        pred, cost = network_with_cost(model, left[None], right[None])
        pixel_features = readout_features(pred, cost, left[None], right[None], evidence)[0].flatten(0, 1)
        keep = near_pixels(pred[0], gt, valid, max_disp, near).flatten().nonzero()[:, 0]
        pred, gt = pred[0].flatten(), gt.flatten()
        keep = keep[torch.randperm(keep.numel(), generator=generator)[:per_pair]]
        features.append(pixel_features[keep])
        preds.append(pred[keep])
        truths.append(gt[keep])
    return torch.cat(features), torch.cat(preds), torch.cat(truths)


def mean_of_last_tenth(losses):
    tail = losses[-max(1, len(losses) // 10):]
    return sum(tail) / len(tail)


def fit(readout, features, preds, truths, steps, batch, generator):
    """L1 on `batch` random samples a step, Adam under a cosine decay; returns the losses."""
    optimizer = torch.optim.Adam(readout.parameters(), lr=1e-3)
    schedule = torch.optim.lr_scheduler.CosineAnnealingLR(optimizer, steps)
    losses = []
    for _ in range(steps):
        pick = torch.randint(preds.numel(), (batch,), generator=generator)
        loss = (readout(preds[pick], features[pick]) - truths[pick]).abs().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        schedule.step()
        losses.append(loss.item())
    return losses


class WithReadout(nn.Module):
    """The network with the readout after its head: what shift_test and the held-out scores run."""

    def __init__(self, model, readout, evidence):
        super().__init__()
        self.model, self.readout, self.evidence, self.max_disp = model, readout, evidence, model.max_disp

    def forward(self, left, right):
        pred, cost = network_with_cost(self.model, left, right)
        with torch.no_grad():
            return self.readout(pred, readout_features(pred, cost, left, right, self.evidence))


def held_out_scores(model, readout, evidence, dataset, pairs, max_disp, near):
    """{network: PooledMetrics' figures and the signed error by gt mod 4 (shift_bias.by_phase) over the labelled
    pixels where p is within `near` px of the truth} for p ("head") and the readout's correction of it, from one
    forward a pair."""
    networks = ("head", "head + readout")
    pooled = {name: PooledMetrics(max_disp) for name in networks}
    errors, truths = {name: [] for name in networks}, []
    for index in range(pairs):
        left, right, gt, valid = dataset[index]
        pred, cost = network_with_cost(model, left[None], right[None])
        with torch.no_grad():
            corrected = readout(pred, readout_features(pred, cost, left[None], right[None], evidence))
        kept = near_pixels(pred[0], gt, valid, max_disp, near)
        truths.append(gt[kept])
        for name, disparity in zip(networks, (pred[0], corrected[0])):
            pooled[name].update(disparity, gt, valid)
            errors[name].append((disparity - gt)[kept])
    return {name: {**pooled[name].compute(), "by_phase": by_phase(torch.cat(errors[name]), torch.cat(truths))}
            for name in networks}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--checkpoint", default=BUNDLED_WEIGHTS["paper"])
    parser.add_argument("--pairs", type=POSITIVE_INT, default=48, help="synthetic training pairs to fit on")
    parser.add_argument("--pair-seed", type=int, default=None,
                        help="the training pairs' seed (default: the last the network trained on)")
    parser.add_argument("--crop", type=MULTIPLE_OF_32, nargs=2, default=[256, 512], metavar=("H", "W"))
    parser.add_argument("--per-pair", type=POSITIVE_INT, default=20000, help="pixels taken from each pair")
    parser.add_argument("--near", type=positive_float, default=2.0,
                        help="px: fit only where p is this close to the truth")
    parser.add_argument("--steps", type=POSITIVE_INT, default=3000)
    parser.add_argument("--batch", type=POSITIVE_INT, default=4096)
    parser.add_argument("--shifts", type=NON_NEGATIVE_INT, nargs="+", default=list(range(16, 28)),
                        help="whole shifts of the shift test, at least one of each residue mod 4")
    parser.add_argument("--held-out", type=NON_NEGATIVE_INT, default=16,
                        help="held-out synthetic pairs to score (768x384)")
    parser.add_argument("--evidence", default="cost", choices=EVIDENCE,
                        help="the readout's inputs: p's place in its bin alone (the control), also the cost around "
                        "p, or also the views compared around p")
    parser.add_argument("--threads", type=POSITIVE_INT, default=None)
    parser.add_argument("--json")
    args = parser.parse_args()
    missing = sorted(set(range(SCALE)) - {d % SCALE for d in args.shifts})
    if missing:
        parser.error(f"--shifts: give at least one shift of each residue mod {SCALE}; none is {missing} mod {SCALE}")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    model, config, seeds = load_network(args.checkpoint, "cpu")
    max_disp = config["max_disp"]
    pair_seed = seeds[-1] if args.pair_seed is None else args.pair_seed
    held_seed = held_out_seed(seeds)
    if pair_seed == held_seed + 1:
        parser.error(f"--pair-seed {pair_seed}: those are the held-out pairs that the readout is scored on")
    start = time.perf_counter()
    train_pairs = make_dataset("synthetic", split="train", seed=pair_seed, size=args.pairs,
                               synthetic=SyntheticConfig(height=args.crop[0], width=args.crop[1], max_disp=max_disp))
    samples = training_samples(model, train_pairs, args.pairs, args.per_pair, args.near, max_disp, args.evidence,
                               generator)
    print(f"{samples[1].numel():,} pixels of {args.pairs} pairs (seed {pair_seed}) in "
          f"{time.perf_counter() - start:.0f} s", flush=True)
    readout = Readout(samples[0].shape[1])
    losses = fit(readout, *samples, args.steps, args.batch, generator)
    before, after = (samples[1] - samples[2]).abs().mean().item(), mean_of_last_tenth(losses)
    print(f"fitted: L1 on those pixels {before:.4f} px with p alone, {after:.4f} with the "
          f"readout (the last 10 % of {args.steps} steps)", flush=True)
    readout.eval()
    networks = {"head": model, "head + readout": WithReadout(model, readout, args.evidence)}
    results = []
    for name, network in networks.items():
        rows = shift_test(network, "cpu", disparities=args.shifts)
        results.append({"part": "shift_test", "network": name, "d": [r["d"] for r in rows],
                        "median": [r["median"] for r in rows], "bad_1": [r["bad_1"] for r in rows]})
        print(f"{name}: shift test median " + " ".join(f"{r['d']:g}:{r['median']:+.3f}" for r in rows), flush=True)
    if args.held_out > 0:
        _, held_out = held_out_pairs(seeds, args.held_out, max_disp)
        for name, metrics in held_out_scores(model, readout, args.evidence, held_out, args.held_out, max_disp,
                                                args.near).items():
            results.append({"part": "held_out", "network": name, "seed": held_seed, "pairs": args.held_out,
                            **{k: metrics[k] for k in ("epe", "bad_1", "bad_2", "bad_3", "by_phase")}})
            print(f"{name}: held-out EPE {metrics['epe']:.3f} px, >1 px {metrics['bad_1']:.2f} %, >3 px "
                  f"{metrics['bad_3']:.2f} %; median error by gt mod 4 within {args.near:g} px of it: "
                  + " ".join(f"{c:g}:{m:+.3f}" for c, m in zip(metrics["by_phase"]["centre"],
                                                               metrics["by_phase"]["median"])), flush=True)
    if args.json:
        env = {"torch": torch.__version__, "date": time.strftime("%Y-%m-%d"),
               "checkpoint": os.path.relpath(args.checkpoint),
               "evidence": args.evidence, "near": args.near, "pairs": args.pairs, "pair_seed": pair_seed,
               "pixels": samples[1].numel(), "steps": args.steps,
               "fit_l1_before": before, "fit_l1_after": after}
        with open(args.json, "w") as f:
            json.dump({"env": env, "results": results}, f, indent=1)


if __name__ == "__main__":
    main()
