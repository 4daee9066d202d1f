"""Command line: `python -m msdc_ext train|eval|predict|demo|bench`."""
import argparse
import dataclasses
import json
import os
import time
import typing

import numpy as np
import torch

from . import train as training
from .data import io

DEFAULT_WEIGHTS = os.path.join(os.path.dirname(__file__), "weights", "msdcnet_synthetic.pt")


def _device(name):
    if name:
        return torch.device(name)
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _load(path, device):
    if path == DEFAULT_WEIGHTS and not os.path.isfile(path):
        raise SystemExit(f"the bundled weights {path} are missing from this install; pass --checkpoint")
    return training.load_checkpoint(path, device)


def _write_outputs(out_dir, disparity, max_disp):
    """Colour PNG, KITTI 16-bit PNG and PFM of one [H, W] disparity map; returns the paths."""
    os.makedirs(out_dir, exist_ok=True)
    paths = {name: os.path.join(out_dir, name) for name in ("disparity.png", "disparity_kitti.png", "disparity.pfm")}
    io.write_png(paths["disparity.png"], io.colorize_disparity(disparity, max_disp))
    io.write_kitti_disparity(paths["disparity_kitti.png"], np.clip(disparity, 0, None))
    io.write_pfm(paths["disparity.pfm"], disparity)
    return paths


def _images(left_path, right_path, device):
    left = torch.from_numpy(io.read_image(left_path)).permute(2, 0, 1)[None].to(device)
    right = torch.from_numpy(io.read_image(right_path)).permute(2, 0, 1)[None].to(device)
    if left.shape != right.shape:
        raise SystemExit(f"left {tuple(left.shape[2:])} and right {tuple(right.shape[2:])} images differ in size")
    return left, right


def predict(args):
    device = _device(args.device)
    model, config = _load(args.checkpoint, device)
    left, right = _images(args.left, args.right, device)
    start = time.perf_counter()
    disparity = training.predict_disparity(model, left, right, args.amp)[0].cpu().numpy()
    elapsed = time.perf_counter() - start
    paths = _write_outputs(args.out, disparity, config["max_disp"])
    print(f"{left.shape[3]}x{left.shape[2]} in {elapsed:.2f} s on {device}: " + ", ".join(paths.values()))


def _eval_dataset(args, max_disp):
    from .data import datasets

    if args.dataset == "synthetic":
        from .data.synthetic import SyntheticConfig

        # seed + 1 is the training loop's validation seed: held out from training (seed)
        synthetic = SyntheticConfig(height=args.height, width=args.width, max_disp=max_disp)
        return datasets.Synthetic(args.limit or 64, synthetic, seed=args.seed + 1)
    if not args.root:
        raise SystemExit(f"--root is required for --dataset {args.dataset}")
    if args.dataset == "sceneflow":
        return datasets.SceneFlow(args.root, "test")
    if args.dataset == "middlebury":
        return datasets.Middlebury2014(args.root)
    kitti = datasets.KITTI2015 if args.dataset == "kitti2015" else datasets.KITTI2012
    return kitti(args.root, args.split)


def evaluate(args):
    device = _device(args.device)
    model, config = _load(args.checkpoint, device)
    dataset = _eval_dataset(args, config["max_disp"])
    start = time.perf_counter()
    if args.dataset in ("kitti2015", "kitti2012"):
        from .metrics import KITTI2015Metrics, disparity_metrics

        d1 = KITTI2015Metrics()
        errors = []
        for index in range(len(dataset) if args.limit is None else min(args.limit, len(dataset))):
            left, right, gt, valid = dataset[index]
            pred = training.predict_disparity(model, left[None].to(device), right[None].to(device), args.amp)[0].cpu()
            foreground = dataset.foreground(index) if hasattr(dataset, "foreground") else None
            d1.update(pred, gt, valid > 0, foreground)
            errors.append(disparity_metrics(pred, gt, valid > 0, thresholds=(2, 3, 5)))
        metrics = {**d1.compute(), "epe": float(np.mean([e["epe"] for e in errors])),
                   "bad_3": float(np.mean([e["bad_3"] for e in errors]))}
    else:
        metrics = training.evaluate(model, dataset, device, config["max_disp"], args.amp, args.limit)
    metrics["seconds"] = time.perf_counter() - start
    if args.dataset not in ("kitti2015", "kitti2012"):
        print(f"{args.dataset}: >1px {metrics['bad_1']:.2f} %  >3px {metrics['bad_3']:.2f} %  "
              f">5px {metrics['bad_5']:.2f} %  MAE {metrics['mae']:.3f}  RMS {metrics['rms']:.3f}  "
              f"({metrics['pixels']} px)")
    print(json.dumps(metrics))


def demo(args):
    """The bundled network on the Middlebury Motorcycle pair shipped with scikit-image (evaluation
    only: it is never used for training or tuning)."""
    import skimage.data

    from .metrics import disparity_metrics

    device = _device(args.device)
    torch.set_num_threads(max(1, os.cpu_count() or 1))
    model, config = _load(args.checkpoint, device)
    left_np, right_np, gt = skimage.data.stereo_motorcycle()
    left = torch.from_numpy(left_np).permute(2, 0, 1)[None].float().div(255).to(device)
    right = torch.from_numpy(right_np).permute(2, 0, 1)[None].float().div(255).to(device)
    start = time.perf_counter()
    disparity = training.predict_disparity(model, left, right, args.amp)[0].cpu().numpy()
    elapsed = time.perf_counter() - start
    valid = np.isfinite(gt) & (gt > 0)
    metrics = disparity_metrics(disparity, np.nan_to_num(gt), valid, thresholds=(1, 2, 3))
    paths = _write_outputs(args.out, disparity, config["max_disp"])
    error_path = os.path.join(args.out, "error.png")
    io.write_png(error_path, io.colorize_error(disparity, np.nan_to_num(gt), valid))
    print(f"MSDC-Net on Middlebury Motorcycle ({left.shape[3]}x{left.shape[2]}), {elapsed:.1f} s on {device}")
    print(f"EPE {metrics['epe']:.3f} px  bad-1 {metrics['bad_1']:.2f} %  bad-2 {metrics['bad_2']:.2f} %  "
          f"bad-3 {metrics['bad_3']:.2f} %  ({metrics['pixels']} labelled px)")
    print("wrote " + ", ".join([*paths.values(), error_path]))


def bench(args):
    from .benchmark import op_share, train_step_throughput

    device = _device(args.device)
    for ops_impl, amp in (("reference", "none"), ("ext", "none"), ("ext", "bf16")):
        row = train_step_throughput(device, args.batch, args.height, args.width, args.max_disp, ops_impl, amp,
                                    steps=args.steps, warmup=args.warmup, small=args.small)
        print(json.dumps(row), flush=True)
    if not args.small:
        print(json.dumps({"op_share_ext": op_share(device, args.batch, args.height, args.width, args.max_disp)}))


def _train_parser(commands):
    parser = commands.add_parser("train", help="train MSDC-Net (single process or under torchrun)",
                                 description=training.__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="YAML or JSON file of TrainConfig fields")
    for f in dataclasses.fields(training.TrainConfig):
        if f.name == "extra":
            continue
        flag = "--" + f.name.replace("_", "-")
        default = f.default
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None)
        elif typing.get_args(f.type)[1:] == (Ellipsis,):  # tuple[int, ...]: any number of values
            parser.add_argument(flag, dest=f.name, nargs="*", type=typing.get_args(f.type)[0], default=None)
        elif isinstance(default, tuple):
            parser.add_argument(flag, dest=f.name, nargs=len(default), type=type(default[0]), default=None)
        else:
            parser.add_argument(flag, dest=f.name, type=type(default), default=None)
    parser.set_defaults(run=training.main)


def main(argv=None):
    parser = argparse.ArgumentParser(prog="python -m msdc_ext", description=__doc__)
    commands = parser.add_subparsers(dest="command", required=True)
    _train_parser(commands)

    def common(sub, checkpoint=True):
        sub.add_argument("--device", default="", help="cpu, cuda or cuda:N (default: cuda if available)")
        sub.add_argument("--amp", default="none", choices=["none", "bf16", "fp16"])
        if checkpoint:
            sub.add_argument("--checkpoint", default=DEFAULT_WEIGHTS, help="training checkpoint or weights file "
                             "(default: the bundled synthetic-data weights)")

    sub = commands.add_parser("eval", help="metrics of a checkpoint on a dataset")
    common(sub)
    sub.add_argument("--dataset", default="synthetic",
                     choices=["synthetic", "sceneflow", "kitti2015", "kitti2012", "middlebury"])
    sub.add_argument("--root", help="dataset root (not needed for synthetic)")
    sub.add_argument("--split", default="val", help="KITTI split: train, val or all")
    sub.add_argument("--limit", type=int, help="evaluate the first N items (synthetic: the set size, default 64)")
    sub.add_argument("--seed", type=int, default=0, help="synthetic: the training seed; pairs come from seed + 1")
    sub.add_argument("--height", type=int, default=256)
    sub.add_argument("--width", type=int, default=512)
    sub.set_defaults(run=evaluate)

    sub = commands.add_parser("predict", help="disparity of one stereo pair")
    common(sub)
    sub.add_argument("left")
    sub.add_argument("right")
    sub.add_argument("--out", required=True, help="output folder")
    sub.set_defaults(run=predict)

    sub = commands.add_parser("demo", help="the bundled network on the Middlebury Motorcycle pair")
    common(sub)
    sub.add_argument("--out", default="demo_output")
    sub.set_defaults(run=demo)

    sub = commands.add_parser("bench", help="training-step throughput: reference vs fused ops, fp32 vs bf16")
    common(sub, checkpoint=False)
    sub.add_argument("--batch", type=int, default=8)
    sub.add_argument("--height", type=int, default=256)
    sub.add_argument("--width", type=int, default=512)
    sub.add_argument("--max-disp", type=int, default=192)
    sub.add_argument("--steps", type=int, default=10)
    sub.add_argument("--warmup", type=int, default=3)
    sub.add_argument("--small", action="store_true", help="the small test configuration (CPU smoke run)")
    sub.set_defaults(run=bench)

    args = parser.parse_args(argv)
    try:
        args.run(args)
    except (ValueError, FileNotFoundError) as error:  # bad input: the message, not a traceback
        raise SystemExit(f"python -m msdc_ext {args.command}: {error}") from error
