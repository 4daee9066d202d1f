"""Command line: `python -m msdc_ext train|eval|predict|demo|export|bench|ablation`.

Each command parses its flags and calls the library. A bad request (a flag, a file, a device, a
checkpoint) ends with one line on stderr, `python -m msdc_ext <command>: <what is wrong>`, and
exit code 2; a training run whose loss is no longer finite ends the same way with exit code 1; `--debug` shows
the traceback instead.
"""
import argparse
import contextlib
import dataclasses
import inspect
import json
import logging
import os
import sys
import time
import typing
import warnings

import numpy as np
import torch

from .arguments import (
    MULTIPLE_OF_32,
    NON_NEGATIVE_INT,
    POSITIVE_INT,
    OneLineErrorParser,
    image_size,
    integer,
    positive_float,
)
from .checkpoint import describe_model
from .config import TrainConfig, field_help
from .data import io
from .data.datasets import (
    DATASETS,
    LABELLED_PIXELS,
    SHIFT_TEST_DISPARITIES,
    held_out_seed,
    make_dataset,
    motorcycle_pair,
    scored_split,
)
from .data.synthetic import SyntheticConfig
from .inference import (
    BUNDLED_WEIGHTS,
    DEFAULT_WEIGHTS,
    DISPARITY_BANDS,
    compile_for_inference,
    evaluate,
    load_network,
    predict_disparity,
    shift_test,
)
from .metrics import disparity_metrics
from .models import check_max_disp
from .paper import INFERENCE_SECONDS
from .runtime import AMP_MODES, progress_bar, resolve_amp, resolve_device
from .stopping import TrainingStopped, ignore_stop_signals
from .studies import STUDIES

TRAIN_EXAMPLE = """example, a run that trains on 2 CPU cores (the compact network at the paper's range):
  python -m msdc_ext train --model compact --crop 128 256 --batch-size 4 --workers 1 \\
      --out-dir runs/compact --time-limit 3600 --resume auto
then the same command again to go on from runs/compact/checkpoint.pt.

When --steps is reached, the run writes its checkpoint and then, unless --val-size is 0, scores the
network on the validation pairs once more (a progress bar, or a line with --no-progress, shows it);
--time-limit ends a run with its checkpoint alone. Ctrl-C (SIGINT) or SIGTERM finishes the step in
flight, writes the checkpoint (a validation under way is dropped) and exits with 130 (SIGINT) or
143 (SIGTERM): --resume auto then goes on as if the run had never stopped. Under torchrun every
process stops after the same step."""


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Keeps the descriptions' line breaks; appends its default to every option's help."""

    def _get_help_string(self, action):
        text = action.help or ""
        if action.option_strings and "(default" not in text and action.default is not argparse.SUPPRESS \
                and not action.required:
            text += " (default: none)" if action.default in (None, "") else " (default: %(default)s)"
        return text


def _network_path(args):
    """The file of --checkpoint, or else of the bundled weights that --weights names."""
    if args.checkpoint is not None:
        if not args.checkpoint:
            raise ValueError("--checkpoint: expected the path of a checkpoint or weights file, got ''")
        if args.weights:
            raise ValueError(f"--checkpoint {args.checkpoint} and --weights {args.weights} both name a network; "
                             "pass one of them")
        path = args.checkpoint
    else:
        path = BUNDLED_WEIGHTS[args.weights or DEFAULT_WEIGHTS]
        if not os.path.isfile(path):
            raise FileNotFoundError(f"the bundled weights {path} are missing from this install; pass --checkpoint")
    return path


def _load(args, device, amp="none", compile=False):
    """The network of --checkpoint, or else the bundled one that --weights names, to run in `amp`, compiled with
    `compile` (compile_for_inference): (model, config, the seeds of the synthetic pairs it trained on)."""
    path = _network_path(args)
    if args.search_range is not None:
        check_max_disp(args.search_range, "--search-range")
    model, config, seeds = load_network(path, device, args.search_range)
    return compile_for_inference(model, device, amp, compile), config, seeds


def _searching(model, config):
    """", searching 0-N px" where --search-range set the network's range, else ""."""
    return "" if model.max_disp == config["max_disp"] else f", searching 0-{model.max_disp} px"


def _compiles(args, device, many_pairs):
    """--compile, or by default whether a compile pays: on CUDA over many pairs (eval), never for one (predict,
    demo), whose CUDA graphs would be recorded on the second call and replayed from the third."""
    if args.compile is not None:
        return args.compile
    return device.type == "cuda" and many_pairs


def _running(args, what, device, compiled):
    """One line on stderr before work that can take a while, so that a quiet terminal is not taken for a hang."""
    if compiled:
        seconds = " (compiled: the first pair of a size takes about a minute)"
    else:
        seconds = " (seconds to a minute on a CPU)" if device.type == "cpu" else ""
    print(f"python -m msdc_ext {args.command}: running {what} on {device}{seconds}", file=sys.stderr, flush=True)


def _write_outputs(out_dir, disparity, max_disp, legend):
    """Colour PNG, KITTI 16-bit PNG and PFM of one [H, W] disparity map; returns the paths."""
    paths = {name: os.path.join(out_dir, name) for name in ("disparity.png", "disparity_kitti.png", "disparity.pfm")}
    io.write_png(paths["disparity.png"], io.colorize_disparity(disparity, max_disp, legend=legend))
    io.write_kitti_disparity(paths["disparity_kitti.png"], np.clip(disparity, 0, None))
    io.write_pfm(paths["disparity.pfm"], disparity)
    return paths


def _pair(left, right, left_name, right_name):
    """[1, 3, H, W] tensors of two views, which must be the same size."""
    if left.shape != right.shape:
        raise ValueError(f"the left image {left_name} is {left.shape[2]}x{left.shape[1]} (WxH) but the right image "
                         f"{right_name} is {right.shape[2]}x{right.shape[1]}; a stereo pair has one size")
    return left[None], right[None]


def predict(args):
    device = resolve_device(args.device)
    amp = resolve_amp(args.amp, device, inference=True)
    left, right = _pair(io.image_tensor(io.read_image(args.left)), io.image_tensor(io.read_image(args.right)),
                        args.left, args.right)
    compiled = _compiles(args, device, many_pairs=False)
    model, config, _ = _load(args, device, amp, compiled)
    io.writable_folder(args.out, "--out")
    _running(args, f"the network on {left.shape[3]}x{left.shape[2]}", device, compiled)
    start = time.perf_counter()
    disparity = predict_disparity(model, left.to(device), right.to(device), amp)[0].cpu().numpy()
    elapsed = time.perf_counter() - start
    paths = _write_outputs(args.out, disparity, model.max_disp, args.legend)
    print(f"{left.shape[3]}x{left.shape[2]} in {elapsed:.2f} s on {device}{_searching(model, config)}: "
          + ", ".join(paths.values()))


def _print_metrics(name, metrics):
    line = (f"{name}: EPE {metrics['epe']:.3f} px  >1px {metrics['bad_1']:.2f} %  >2px {metrics['bad_2']:.2f} %  "
            f">3px {metrics['bad_3']:.2f} %  >5px {metrics['bad_5']:.2f} %  D1 {metrics['d1_all']:.2f} %  "
            f"RMS {metrics['rms']:.3f}  ({metrics['pixels']} px)")
    print(line)
    for key, band in metrics.items():
        if key.startswith("band_") and band["pixels"]:
            lo, hi = key.split("_")[1:]
            print(f"  gt {lo}-{hi} px: EPE {band['epe']:.3f} px  >3px {band['bad_3']:.2f} %  ({band['pixels']} px)")


def evaluate_command(args):
    device = resolve_device(args.device)
    amp = resolve_amp(args.amp, device, inference=True)
    if args.dataset != "synthetic" and args.seed is not None:
        raise ValueError(f"--seed: only the synthetic pairs have a seed, not dataset {args.dataset!r}")
    if args.dataset != "synthetic" and (args.height, args.width) != (None, None):
        raise ValueError(f"--height and --width: the synthetic pairs' size; dataset {args.dataset!r} is scored at its "
                         "own")
    if args.dataset == "synthetic" and args.data_root and not args.shift_test:
        raise ValueError("--data-root: the synthetic pairs are rendered, not read; it goes with the other --dataset "
                         "choices")
    split = scored_split(args.dataset, args.split, "--split")
    if args.shift_test:
        return _shift_test(args, device, amp)
    if args.shifts is not None:
        raise ValueError("--shifts: the disparities of --shift-test, which was not given")
    compiled = _compiles(args, device, many_pairs=True)
    model, config, trained_seeds = _load(args, device, amp, compiled)
    seed = held_out_seed(trained_seeds, args.seed) if args.dataset == "synthetic" else 0
    synthetic = SyntheticConfig(height=args.height or 384, width=args.width or 768, max_disp=args.max_disp)
    dataset = make_dataset(args.dataset, args.data_root, split, synthetic=synthetic, size=args.limit or 64,
                           seed=seed, occluded=args.occluded)
    if compiled:
        _running(args, f"the network on {min(len(dataset), args.limit or len(dataset))} pairs", device, compiled)
    start = time.perf_counter()
    metrics = evaluate(model, dataset, device, args.max_disp, amp, args.limit, DISPARITY_BANDS, progress=args.progress)
    if not metrics:
        raise ValueError(f"dataset {args.dataset!r} has no item to evaluate")
    metrics["seconds"] = time.perf_counter() - start
    metrics.update(occluded=args.occluded, max_disp=args.max_disp, search_range=model.max_disp)
    if args.dataset == "synthetic":
        metrics["seed"] = seed
    pairs = f"synthetic (seed {seed}'s held-out pairs)" if args.dataset == "synthetic" else args.dataset
    _print_metrics(f"{pairs}, {'all labelled' if args.occluded == 'occ' else 'visible'} pixels"
                   f"{_searching(model, config)}", metrics)
    print(json.dumps(metrics))


def _shift_test(args, device, amp):
    if args.dataset != "synthetic" or args.data_root:
        raise ValueError(f"--shift-test scores shifted photographs, not --dataset {args.dataset} or a --data-root")
    if args.limit is not None:
        raise ValueError("--limit: the shift test scores its two photographs at every shift")
    if (args.height, args.width) != (None, None):
        raise ValueError("--height and --width: the synthetic pairs' size; the shift test crops its photographs to "
                         "640x384 (WxH)")
    if args.split is not None:
        raise ValueError("--split: the shift test scores its photographs, which have no splits")
    shifts = args.shifts or SHIFT_TEST_DISPARITIES
    if any(not (0 < d < 400) for d in shifts):
        raise ValueError(f"--shifts: expected disparities between 0 and 400 px, got {shifts}")
    model, config, _ = _load(args, device, amp, _compiles(args, device, many_pairs=True))
    if max(shifts) >= model.max_disp:
        raise ValueError(f"--shifts: {max(shifts):g} px is beyond the 0-{model.max_disp} px the network searches")
    metrics = shift_test(model, device, amp, shifts, progress=args.progress)
    print(f"shift test: {', '.join(metrics[0]['photographs'])} shifted by d px{_searching(model, config)}; signed "
          "error (pred - d) over their interiors")
    for row in metrics:
        print(f"  d {row['d']:g} px: median {row['median']:+.3f} px  mean {row['mean']:+.3f} px  "
              f">1px {row['bad_1']:.2f} %  ({row['pixels']} px)")
    print(json.dumps({"shift_test": metrics, "search_range": model.max_disp}))


def demo(args):
    """The bundled network on the Middlebury Motorcycle pair shipped with scikit-image (evaluation
    only: it is never used for training or tuning)."""
    device = resolve_device(args.device)
    amp = resolve_amp(args.amp, device, inference=True)
    if "OMP_NUM_THREADS" not in os.environ:  # every core for the one pair, unless the user chose a number
        torch.set_num_threads(max(1, os.cpu_count() or 1))
    compiled = _compiles(args, device, many_pairs=False)
    model, config, _ = _load(args, device, amp, compiled)
    left, right, gt, valid = motorcycle_pair()
    io.writable_folder(args.out, "--out")
    _running(args, f"the network on Middlebury Motorcycle ({left.shape[2]}x{left.shape[1]})", device, compiled)
    start = time.perf_counter()
    disparity = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu().numpy()
    elapsed = time.perf_counter() - start
    gt, valid = gt.numpy(), valid.numpy() > 0
    metrics = disparity_metrics(disparity, gt, valid, thresholds=(1, 2, 3))
    paths = _write_outputs(args.out, disparity, model.max_disp, args.legend)
    error_path = os.path.join(args.out, "error.png")
    io.write_png(error_path, io.colorize_error(disparity, gt, valid, legend=args.legend))
    print(f"MSDC-Net ({describe_model(config)}{_searching(model, config)}) on Middlebury Motorcycle "
          f"({left.shape[2]}x{left.shape[1]}), {elapsed:.1f} s on {device}")
    print(f"EPE {metrics['epe']:.3f} px  bad-1 {metrics['bad_1']:.2f} %  bad-2 {metrics['bad_2']:.2f} %  "
          f"bad-3 {metrics['bad_3']:.2f} %  ({metrics['pixels']} labelled px)")
    print("wrote " + ", ".join([*paths.values(), error_path]))


@contextlib.contextmanager
def _quiet_logger(name):
    logger = logging.getLogger(name)
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def export_command(args):
    try:
        from . import onnx as msdc_onnx  # the [onnx] extra
    except ImportError as error:
        raise ValueError(str(error)) from None
    if not args.onnx or os.path.isdir(args.onnx):
        raise ValueError(f"--onnx {args.onnx!r}: expected the path of a file to write")
    network = _network_path(args)
    if os.path.exists(args.onnx) and os.path.exists(network) and os.path.samefile(args.onnx, network):
        raise ValueError(f"--onnx {args.onnx!r} is the network file it exports; give another path")
    model, config, _ = _load(args, torch.device("cpu"))
    io.writable_folder(os.path.dirname(args.onnx) or ".", "--onnx")
    precision = "float16" if args.fp16 else "float32"
    print(f"python -m msdc_ext export: tracing MSDC-Net ({describe_model(config)}{_searching(model, config)}) in "
          f"{precision} at {args.width}x{args.height} (WxH)", file=sys.stderr, flush=True)
    start = time.perf_counter()
    with warnings.catch_warnings(), _quiet_logger("torch.onnx"):  # the exporter's notes on its own internals
        warnings.simplefilter("ignore")
        proto = msdc_onnx.export_msdcnet(model, args.onnx, args.height, args.width, fp16=args.fp16)
    print(f"wrote {args.onnx}: {len(proto.graph.node)} nodes, opset {msdc_onnx.OPSET}, {precision}, "
          f"{os.path.getsize(args.onnx) / 2**20:.1f} MiB, in {time.perf_counter() - start:.0f} s")
    if args.check:
        difference = msdc_onnx.onnxruntime_difference(args.onnx, model)
        print(f"onnxruntime on a random 256x128 pair: largest difference from PyTorch's float32 disparity "
              f"{difference:.2g} px")


def bench_inference(args, device):
    from .benchmark import INFERENCE_PATHS, inference_latency, inference_pair

    training_flags = [f"--{name.replace('_', '-')}" for name in ("batch", "height", "width", "max_disp", "amp")
                      if getattr(args, name) is not None]
    if training_flags:
        raise ValueError(f"{', '.join(training_flags)}: the training step's options; --inference takes --sizes and "
                         "times each precision of its own")
    if args.warmup == 0:
        raise ValueError("--warmup 0: --inference needs an untimed run first (the compiled paths compile in it)")
    paths = list(INFERENCE_PATHS) if device.type == "cuda" else ["eager fp32"]
    sizes = args.sizes or ([(64, 128)] if args.small else [(384, 1248), (540, 960)])
    print(json.dumps({"paper_seconds": INFERENCE_SECONDS}))
    for height, width in sizes:
        pair = inference_pair(height, width, args.small)
        reference = None  # the first path's disparity (eager fp32): each other path's difference from it
        for path in paths:
            row, disparity = inference_latency(device, height, width, path, args.steps or (3 if args.small else 10),
                                               args.warmup or 1, args.small, pair, reference)
            reference = disparity if reference is None else reference
            print(json.dumps(row), flush=True)


def bench(args):
    from .benchmark import op_share, train_step_throughput

    device = resolve_device(args.device)
    if args.inference:
        return bench_inference(args, device)
    if args.sizes:
        raise ValueError("--sizes: the image sizes of --inference, which was not given; the training step takes "
                         "--height and --width")
    sizes = dict(batch=2, height=64, width=128, max_disp=32, steps=3, warmup=1) if args.small else \
        dict(batch=8, height=256, width=512, max_disp=192, steps=10, warmup=3)
    sizes.update({k: getattr(args, k) for k in sizes if getattr(args, k) is not None})
    if args.amp is None:  # the standard comparison: the PyTorch ops, ours, ours in bf16
        configs = (("reference", "none"), ("ext", "none"), ("ext", "bf16"))
    else:
        amp = resolve_amp(args.amp, device, measure_cpu_half=True)  # a benchmark may time the slow path
        configs = (("reference", amp), ("ext", amp))
    bar = progress_bar(len(configs) * (sizes["steps"] + sizes["warmup"]), "bench") if args.progress else None
    try:
        for ops_impl, amp in configs:
            row = train_step_throughput(device, sizes["batch"], sizes["height"], sizes["width"], sizes["max_disp"],
                                        steps=sizes["steps"], warmup=sizes["warmup"], ops_impl=ops_impl, amp=amp,
                                        small=args.small, progress=bar.update if bar is not None else None)
            print(json.dumps(row), flush=True)
    finally:
        if bar is not None:
            bar.close()
    if not args.small:
        print(json.dumps({"op_share_ext": op_share(device, sizes["batch"], sizes["height"], sizes["width"],
                                                   sizes["max_disp"])}))


def ablation(args):
    from .ablation import markdown_table, run_ablation  # it trains: loaded only for this command

    out_dir = args.out_dir or ("runs/ablation" if args.study == "architecture" else f"runs/ablation_{args.study}")
    report = run_ablation(
        args.model_width, out_dir, steps=args.steps, time_limit=args.time_limit, limit=args.limit,
        eval_size=tuple(args.eval_size), device=args.device, amp=args.amp, progress=args.progress,
        motorcycle=args.motorcycle, study=args.study, variants=args.variants, crop=tuple(args.crop),
        max_disp=args.max_disp, batch_size=args.batch_size, workers=args.workers, seed=args.seed, lr=args.lr,
        occluded=args.occluded, init=args.init, val_size=0, tensorboard=False, log_every=args.log_every,
        checkpoint_every=args.checkpoint_every)
    print(markdown_table(report))


def _train_config(args):
    fields = {f.name for f in dataclasses.fields(TrainConfig)}
    overrides = {k: v for k, v in vars(args).items() if k in fields and v is not None}
    for name in ("init", "data_root", "out_dir"):  # an empty flag is an unset variable, not "none"
        if overrides.get(name) == "":
            raise ValueError(f"--{name.replace('_', '-')}: expected a path, got ''")
    config = TrainConfig.from_file(args.config, **overrides) if args.config else TrainConfig(**overrides)
    if config.dataset == "synthetic" and overrides.get("data_root"):  # a config file's may stay, unused
        raise ValueError("--data-root: the synthetic pairs are rendered, not read; it goes with the other --dataset "
                         "choices")
    return config


def train_command(args):
    config = _train_config(args)
    from .train import main as train_main  # the training loop is loaded only for this command

    train_main(config)


def _add_train_flags(parser):
    parser.add_argument("--config", default=None, metavar="FILE",
                        help="YAML or JSON file of these options; the flags given override it (default: none)")
    for f in dataclasses.fields(TrainConfig):
        if f.name == "extra":
            continue
        flag = "--" + f.name.replace("_", "-")
        if f.name == "synthetic":
            parser.add_argument(flag, dest=f.name, nargs="+", type=_key_value, action=_Mapping, default=None,
                                metavar="KEY=VALUE", help=f"{field_help(f)} (default: none)")
            continue
        default = f.default
        shown = (" ".join(map(str, default)) or "none") if isinstance(default, tuple) else \
            (repr(default) if default == "" else default)
        help_text = f"{field_help(f)} (default: {shown})".replace("%", "%%")
        if isinstance(default, bool):
            parser.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=None,
                                help=help_text)
        elif typing.get_args(f.type)[1:] == (Ellipsis,):  # tuple[int, ...]: any number of values
            parser.add_argument(flag, dest=f.name, nargs="*", type=typing.get_args(f.type)[0], default=None,
                                metavar="STEP", help=help_text)
        elif isinstance(default, tuple):
            parser.add_argument(flag, dest=f.name, nargs=len(default), type=type(default[0]), default=None,
                                metavar=f.name.upper(), help=help_text)
        else:
            parser.add_argument(flag, dest=f.name, type=type(default), default=None, metavar=f.name.upper(),
                                help=help_text)


def _key_value(text):
    """KEY=VALUE with a JSON value (0.5, false, [2, 6]) or a Python number (.5); anything else stays a
    string, for the option's own check to name."""
    key, sep, value = text.partition("=")
    if not sep or not key:
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    try:
        return key, json.loads(value)
    except json.JSONDecodeError:
        pass
    try:
        return key, float(value)
    except ValueError:
        return key, value


class _Mapping(argparse.Action):
    """Collects KEY=VALUE pairs into a dict; a flag given twice adds to it."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, {**(getattr(namespace, self.dest) or {}), **dict(values)})


def _train_parser(commands, common=()):
    parser = commands.add_parser("train", help="train MSDC-Net (single process or under torchrun)",
                                 description=inspect.cleandoc(TrainConfig.__doc__), epilog=TRAIN_EXAMPLE,
                                 parents=list(common), formatter_class=argparse.RawDescriptionHelpFormatter)
    _add_train_flags(parser)
    parser.set_defaults(run=train_command)
    return parser


def build_parser():
    parser = OneLineErrorParser(prog="python -m msdc_ext", description=__doc__, formatter_class=_Formatter)
    commands = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    debug = argparse.ArgumentParser(add_help=False)
    debug.add_argument("--debug", action="store_true", help="show the traceback of an error (default: off)")
    _train_parser(commands, (debug,))

    def runtime_options(checkpoint=True, amp_default="auto", device=True):
        options = argparse.ArgumentParser(add_help=False)
        if device:
            options.add_argument("--device", default="",
                                 help="cpu, cuda or cuda:N (default: cuda if available, else cpu)")
            if not amp_default:
                amp_help = ("mixed precision of both paths (default: three rows, the PyTorch ops and ours in fp32, "
                            "ours in bf16)")
            elif checkpoint:  # predict, eval, demo
                amp_help = ("mixed precision; auto is fp16 on CUDA (its disparities closer to float32's than bf16's) "
                            "and none on the CPU")
            else:
                amp_help = "mixed precision; auto is bf16 on CUDA and none on the CPU"
            options.add_argument("--amp", default=amp_default, choices=AMP_MODES, help=amp_help)
        if checkpoint:
            options.add_argument("--weights", default=None, choices=sorted(BUNDLED_WEIGHTS),
                                 help="which bundled network to load: paper (4.7M parameters) or compact (0.37M, for "
                                 f"quick CPU use) (default: {DEFAULT_WEIGHTS})")
            options.add_argument("--checkpoint", default=None,
                                 help="a training checkpoint or weights file to load instead of the bundled ones")
            options.add_argument("--search-range", type=int, default=None, metavar="PX",
                                 help="the disparities the network searches, 0 to PX, a multiple of 32 (default: "
                                 "the max_disp it was trained with): a smaller range shrinks the 3D part in "
                                 "proportion (the 2D part stays) and cannot find a larger disparity; a larger one "
                                 "runs, though the network never saw it in training. eval still scores its own "
                                 "--max-disp range")
        if checkpoint and device:  # predict, eval, demo
            options.add_argument("--compile", action=argparse.BooleanOptionalAction, default=None,
                                 help="torch.compile the network, on CUDA with its kernels replayed as CUDA graphs "
                                 "(the fastest path bench --inference timed), at about a minute's compile for "
                                 "the first pair of each size, which pays off over many pairs (default: eval compiles "
                                 "on CUDA; predict and demo, one pair each, run eager)")
        return options

    def add(name, help, parents):
        return commands.add_parser(name, help=help, description=help, parents=[debug, *parents],
                                   formatter_class=_Formatter)

    def legend(default):
        options = argparse.ArgumentParser(add_help=False)
        options.add_argument("--legend", action=argparse.BooleanOptionalAction, default=default,
                             help="draw the colour scale, in px, under the colour pictures")
        return options

    sub = add("eval", "metrics of a checkpoint on a dataset: EPE, >1/2/3/5 px, D1, and per disparity band",
              [runtime_options()])
    sub.add_argument("--dataset", default="synthetic", choices=DATASETS,
                     help="synthetic: held-out procedural pairs (never trained on); the others read --data-root")
    sub.add_argument("--data-root", "--root", dest="data_root", default="",
                     help="dataset folder, refused with synthetic, whose pairs are rendered (--root is a deprecated "
                     "alias)")
    sub.add_argument("--split", default=None, help="the split to score, one with ground truth: KITTI val, train or "
                     "all; Scene Flow test or train; synthetic val, the held-out pairs; none for Middlebury (default: "
                     "the first of each)")
    sub.add_argument("--limit", type=POSITIVE_INT, default=None,
                     help="evaluate the first N items (synthetic: 64 pairs)")
    sub.add_argument("--seed", type=NON_NEGATIVE_INT, default=None,
                     help="synthetic: the training seed whose held-out pairs to use, rendered from seed + 1 "
                     "(default: the first training seed of the network, counting the runs its weights started from, "
                     "whose held-out pairs it never trained on)")
    sub.add_argument("--height", type=POSITIVE_INT, default=None, help="synthetic pair height (default: 384)")
    sub.add_argument("--width", type=POSITIVE_INT, default=None, help="synthetic pair width (default: 768)")
    sub.add_argument("--max-disp", type=POSITIVE_INT, default=192,
                     help="the evaluated range, pixels with 0 < gt < this, whatever the network's own (a network "
                     "of a smaller range is charged for the rest)")
    sub.add_argument("--occluded", default="occ", choices=LABELLED_PIXELS,
                     help="synthetic and KITTI: occ scores every labelled pixel, occluded and out-of-frame ones "
                     "included; noc only those visible in both views")
    sub.add_argument("--shift-test", action="store_true",
                     help="instead of a dataset, natural photographs that are not training textures (the Motorcycle "
                     "left view, scikit-image's retina), each paired with itself shifted by d px (bicubic): the median "
                     "and mean signed error and >1 px over their interiors, per d; the photographs are 640x384 crops, "
                     "so --height, --width, --limit and --split are refused with it (default: off)")
    sub.add_argument("--shifts", type=positive_float, nargs="+", default=None, metavar="D",
                     help="the shift test's disparities (default: " + " ".join(map(str, SHIFT_TEST_DISPARITIES)) + ")")
    sub.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar")
    sub.set_defaults(run=evaluate_command)

    sub = add("predict", "disparity of one stereo pair: colour PNG, KITTI 16-bit PNG (disparity x 256, 0 = none) "
              "and PFM", [runtime_options(), legend(False)])
    sub.add_argument("left", help="left image (PNG, JPEG, ...)")
    sub.add_argument("right", help="right image, the same size")
    sub.add_argument("--out", required=True, help="output folder (required)")
    sub.set_defaults(run=predict)

    sub = add("demo", "the bundled network on the Middlebury Motorcycle pair (evaluation only)",
              [runtime_options(), legend(True)])
    sub.add_argument("--out", default="demo_output", help="output folder")
    sub.set_defaults(run=demo)

    sub = add("export", "the network as an ONNX file of standard operators, checked in onnxruntime: inputs left "
              "and right [B, 3, H, W] in [0, 1], output disparity [B, H, W], with B, H and W dynamic (H and W "
              "multiples of 32)", [runtime_options(device=False)])
    sub.add_argument("--onnx", required=True, metavar="PATH", help="the ONNX file to write (required)")
    # torch.export fixes a dimension traced at one multiple: the sizes that stay dynamic start at two
    trace_size = integer(64, 32, expected="a multiple of 32 from 64")
    sub.add_argument("--height", type=trace_size, default=384,
                     help="the image height the graph is traced at, a multiple of 32 from 64; the file takes any")
    sub.add_argument("--width", type=trace_size, default=1248,
                     help="the image width the graph is traced at, a multiple of 32 from 64; the file takes any")
    sub.add_argument("--fp16", action="store_true",
                     help="the network in float16, its inputs and disparity in float32 (default: float32)")
    sub.add_argument("--check", action=argparse.BooleanOptionalAction, default=True,
                     help="run the file in onnxruntime on a random 256x128 pair and print its largest difference "
                     "from PyTorch's float32 disparity")
    sub.set_defaults(run=export_command)

    sub = add("bench", "training-step throughput (the PyTorch ops against the fused ones, fp32 and bf16), or with "
              "--inference the B=1 prediction latency",
              [runtime_options(checkpoint=False, amp_default=None)])
    sub.add_argument("--small", action="store_true", help="the small test network at 64x128, batch 2, D32: a quick "
                     "CPU run")
    sub.add_argument("--inference", action="store_true",
                     help="B=1 prediction latency of the bundled paper-size weights on a held-out synthetic pair (at "
                     "KITTI's 1248x384 (WxH) and Scene Flow's 960x540 unless --sizes): eager fp32, bf16 and fp16, "
                     "compiled fp16, CUDA graph fp16, compiled + CUDA graph bf16 and fp16 (on CUDA; eager fp32 alone "
                     "on the CPU), with each path's mean and largest difference from eager fp32's disparity")
    sub.add_argument("--sizes", nargs="+", type=image_size, default=None, metavar="HxW",
                     help="--inference's image sizes (default: 384x1248 540x960, or 64x128 with --small)")
    for name, kind, help in (
            ("batch", POSITIVE_INT, "the training step's pairs per step (default: 8, or 2 with --small)"),
            ("height", MULTIPLE_OF_32, "the training step's image height, a multiple of 32 (default: 256, or 64 "
             "with --small)"),
            ("width", MULTIPLE_OF_32, "the training step's image width, a multiple of 32 (default: 512, or 128 with "
             "--small)"),
            ("max-disp", MULTIPLE_OF_32, "the training step's disparity range, a multiple of 32 (default: 192, or 32 "
             "with --small)"),
            ("steps", POSITIVE_INT, "timed steps (default: 10, or 3 with --small)"),
            ("warmup", NON_NEGATIVE_INT, "untimed steps first (default: 3, or 1 with --small or --inference, which "
             "needs one)")):
        sub.add_argument(f"--{name}", type=kind, default=None, help=help)
    sub.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="show a progress bar")
    sub.set_defaults(run=bench)

    sub = add("ablation", "train variants of one recipe the same way, evaluate and tabulate them: the paper's "
              "Table 1 (--study architecture), or the training data's realism and augmentation (--study data)",
              [runtime_options(checkpoint=False)])
    sub.add_argument("--study", default="architecture", choices=STUDIES,
                     help="architecture: the four variants of Table 1; data: the recipe with one realism or "
                          "augmentation change left out per row, and the full recipe at another seed")
    sub.add_argument("--width", dest="model_width", default="compact", choices=["compact", "paper"],
                     help="the network width of every variant")
    budget = sub.add_mutually_exclusive_group(required=True)
    budget.add_argument("--steps", type=POSITIVE_INT, help="training steps per variant (default: none; or "
                        "--time-limit)")
    budget.add_argument("--time-limit", type=positive_float, help="training seconds per variant (default: none; or "
                        "--steps)")
    sub.add_argument("--limit", type=POSITIVE_INT, default=64, help="held-out synthetic pairs to evaluate on")
    sub.add_argument("--eval-size", type=POSITIVE_INT, nargs=2, default=[384, 768], metavar=("HEIGHT", "WIDTH"),
                     help="size of the held-out synthetic pairs")
    sub.add_argument("--out-dir", default=None, help="one folder per variant, and table.md / table.json (default: "
                     "runs/ablation, or runs/ablation_data for --study data)")
    sub.add_argument("--variants", nargs="+", default=None,
                     choices=[name for study in STUDIES.values() for name in study],
                     metavar="VARIANT", help="the variants to train here (default: all of the study), in the "
                     "table's order; architecture: " + ", ".join(STUDIES["architecture"]) + "; data: " +
                     ", ".join(STUDIES["data"]) + ". Runs given disjoint variants and one --out-dir fill one table")
    defaults = TrainConfig()  # the training options the variants share, with train's defaults
    sub.add_argument("--crop", type=MULTIPLE_OF_32, nargs=2, default=list(defaults.crop),
                     metavar=("HEIGHT", "WIDTH"), help="training crop, multiples of 32")
    for name, kind in (("max_disp", MULTIPLE_OF_32), ("batch_size", POSITIVE_INT), ("workers", NON_NEGATIVE_INT),
                       ("seed", NON_NEGATIVE_INT), ("log_every", POSITIVE_INT), ("checkpoint_every", POSITIVE_INT)):
        field = TrainConfig.__dataclass_fields__[name]
        sub.add_argument("--" + name.replace("_", "-"), type=kind, default=getattr(defaults, name),
                         help=field_help(field).replace("%", "%%"))
    sub.add_argument("--lr", type=positive_float, default=defaults.lr,
                     help=field_help(TrainConfig.__dataclass_fields__["lr"]))
    sub.add_argument("--occluded", default=defaults.occluded, choices=LABELLED_PIXELS,
                     help="the labelled pixels of training and of the held-out scores: occ all of them, noc only those "
                     "visible in both views")
    sub.add_argument("--init", default="", help="data study: weights every variant starts from, of the study's width, "
                     "e.g. msdc_ext/weights/msdcnet_compact.pt (default: none, from scratch)")
    sub.add_argument("--motorcycle", action=argparse.BooleanOptionalAction, default=True,
                     help="also evaluate on the Middlebury Motorcycle pair (read only)")
    sub.add_argument("--progress", action=argparse.BooleanOptionalAction, default=True, help="show progress bars")
    sub.set_defaults(run=ablation)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        args.run(args)
    except TrainingStopped as stopped:  # its state is saved: one line says how to go on
        ignore_stop_signals()  # a further signal would only break the data workers' shutdown
        if int(os.environ.get("RANK", "0")) == 0:
            print(f"msdc_ext {args.command}: {stopped}", flush=True)
        sys.exit(stopped.exit_code)
    except KeyboardInterrupt:  # the commands that only read: nothing to save
        print(f"python -m msdc_ext {args.command}: interrupted", file=sys.stderr)
        sys.exit(130)
    except FloatingPointError as error:  # a run that diverged: its message says what is kept; not a usage error
        if args.debug:
            raise
        print(f"python -m msdc_ext {args.command}: {error}", file=sys.stderr)
        sys.exit(1)
    except (ValueError, OSError, RuntimeError) as error:
        if args.debug:
            raise
        message = str(error).strip().splitlines()[0] if str(error).strip() else type(error).__name__
        print(f"python -m msdc_ext {args.command}: {message}", file=sys.stderr)
        sys.exit(2)
