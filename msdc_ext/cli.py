"""Command line: `python -m msdc_ext demo`."""
import argparse
import time

import torch
import torch.nn.functional as F

from . import ops


def _textured_pair(height, width, background_disp, foreground_disp, seed):
    """A fronto-parallel background and a nearer rectangle, both textured with smoothed noise.
    Returns left, right [1, 3, H, W] and the left-view disparity [H, W]."""
    generator = torch.Generator().manual_seed(seed)
    margin = foreground_disp + 1
    texture = F.avg_pool2d(torch.rand(1, 3, height, width + margin, generator=generator), 3, 1, 1)
    patch = F.avg_pool2d(torch.rand(1, 3, height // 2, width // 3, generator=generator), 3, 1, 1)
    top, col = height // 4, width // 3

    def render(view_shift):  # view_shift(d): how far a point of disparity d moves in this view
        image = texture[..., view_shift(background_disp): view_shift(background_disp) + width].clone()
        x0 = col - view_shift(foreground_disp) + view_shift(0)
        image[..., top: top + patch.shape[2], x0: x0 + patch.shape[3]] = patch
        return image

    left = render(lambda d: 0)
    right = render(lambda d: d)  # right pixel (h, w - d) sees left pixel (h, w)
    disparity = torch.full((height, width), float(background_disp))
    disparity[top: top + patch.shape[2], col: col + patch.shape[3]] = foreground_disp
    return left, right, disparity


def demo(args):
    """Block matching with the fused ops: concat volume -> SAD cost -> box filter -> soft-argmin."""
    left, right, truth = _textured_pair(args.height, args.width, 6, 17, args.seed)
    start = time.perf_counter()
    volume = ops.cost_volume(left, right, args.max_disp)
    channels = left.shape[1]
    cost = (volume[:, :channels] - volume[:, channels:]).abs().sum(1)  # [1, D, H, W]
    cost = F.avg_pool2d(cost, 7, 1, 3, count_include_pad=False)
    disparity = ops.soft_argmin(cost * args.sharpness)[0]
    elapsed = time.perf_counter() - start
    valid = torch.arange(args.width)[None, :] >= truth  # pixels with a match in the right view
    error = (disparity - truth).abs()[valid]
    print(f"msdc_ext demo: {args.width}x{args.height} synthetic pair, max_disp {args.max_disp}, "
          f"{elapsed * 1e3:.1f} ms on {left.device}")
    print(f"EPE {error.mean():.3f} px, bad-1 {(error > 1).float().mean() * 100:.2f} %, "
          f"bad-3 {(error > 3).float().mean() * 100:.2f} %")


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m msdc_ext", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    demo_parser = commands.add_parser("demo", help="match a synthetic stereo pair with the fused ops")
    demo_parser.add_argument("--height", type=int, default=120)
    demo_parser.add_argument("--width", type=int, default=200)
    demo_parser.add_argument("--max-disp", type=int, default=32)
    demo_parser.add_argument("--sharpness", type=float, default=100.0, help="scale on the cost before the softmax (inverse temperature)")
    demo_parser.add_argument("--seed", type=int, default=0)
    demo_parser.set_defaults(run=demo)
    args = parser.parse_args(argv)
    args.run(args)
