"""Inference: building MSDC-Net from a config, loading checkpoints, predicting disparity for
images of any size, and evaluating on a dataset (Table 1 metrics, D1 and per-band figures)."""
import math
import os

import torch

from .checkpoint import describe_model, read_checkpoint, synthetic_seeds
from .data.datasets import SHIFT_TEST_DISPARITIES, shift_test_photographs, shifted_pair
from .metrics import PooledMetrics, beyond
from .models import MSDCNet, check_image_pair, crop_to, msdcnet_compact, msdcnet_small, pad_to_multiple
from .runtime import Autocast, autocast, progress_bar

__all__ = ["MODEL_PRESETS", "DISPARITY_BANDS", "BUNDLED_WEIGHTS", "DEFAULT_WEIGHTS", "build_model", "load_checkpoint",
           "load_network", "compile_for_inference", "predict_disparity", "evaluate", "shift_test"]

# the shipped networks by name (msdc_ext/weights/WEIGHTS.md says how each was trained), and the one
# that predict, eval and demo load unless told otherwise
BUNDLED_WEIGHTS = {name: os.path.join(os.path.dirname(__file__), "weights", f"msdcnet_{name}.pt")
                   for name in ("paper", "compact")}
DEFAULT_WEIGHTS = "paper"

MODEL_PRESETS = {"paper": MSDCNet, "compact": msdcnet_compact, "small": msdcnet_small}

# the ranges evaluate() reports separately, so that a range gap can't hide in an average
DISPARITY_BANDS = ((0, 48), (48, 96), (96, 192))


def build_model(config):
    """The network a config dict describes ("model", "max_disp", and optionally "recovery", "ops",
    "fused_stem", and the ablation variant's "features" and "matching")."""
    return MODEL_PRESETS[config["model"]](
        max_disp=config["max_disp"], recovery=config.get("recovery", "trilinear"), ops=config.get("ops", "ext"),
        fused_stem=config.get("fused_stem", False), features=config.get("features", "multiscale"),
        matching=config.get("matching", "multiscale"))


def load_checkpoint(path, device="cpu", state=None, search_range=None):
    """A training checkpoint or a weights file -> (model in eval mode, config dict). `state` is
    the file's content when the caller has read it already (with read_checkpoint). With
    `search_range`, the network searches 0 to that many px instead of its training range (its 3D
    convs share their weights across disparities): `model.max_disp` is the range it searches,
    and the config stays the one it trained with. A checkpoint with a weight average (--ema-decay)
    loads the average, the weights export_weights ships. The network's first 3D conv runs fused
    (`MSDCNet(fused_stem=True)`)."""
    state = read_checkpoint(path) if state is None else state
    config = state["config"]
    if config.get("model") not in MODEL_PRESETS:
        raise ValueError(f"checkpoint {path!r} names an unknown model {config.get('model')!r}; "
                         f"expected one of {sorted(MODEL_PRESETS)}")
    # the fused stem whatever the run trained with: the same network, without the cost volume in memory
    network = {**config, "fused_stem": True}
    if search_range is not None:
        network["max_disp"] = search_range
    try:
        model = build_model(network)
    except ValueError as error:  # a value of its config that no network takes
        raise ValueError(f"checkpoint {path!r}: {error}") from None
    try:
        weights = state.get("ema", state["model"])
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in weights.items()})
    except RuntimeError as error:  # the first line only says that there are errors: the next says which
        lines = [line.strip() for line in str(error).splitlines() if line.strip()]
        detail = lines[1] if len(lines) > 1 else lines[0]
        raise ValueError(f"checkpoint {path!r}: its weights do not fit {describe_model(config)} "
                         f"({detail[:300]}{'...' if len(detail) > 300 else ''})") from None
    return model.to(device).eval(), config


def load_network(path, device="cpu", search_range=None):
    """A checkpoint or weights file -> (model in eval mode, config dict, the seeds of the synthetic
    pairs it trained on, as `synthetic_seeds` reads them: their held-out pairs are the ones to score).
    `search_range` as for load_checkpoint."""
    state = read_checkpoint(path)
    return (*load_checkpoint(path, device, state, search_range), synthetic_seeds(state))


def compile_for_inference(model, device, amp, compile):
    """The network as predict, eval and demo run it on `device` in `amp` (a resolved mode): as it is, or with
    `compile` compiled. On CUDA, compiling means Inductor's kernels replayed as CUDA graphs (torch.compile's
    reduce-overhead mode: the fastest B=1 path that `bench --inference` timed); on the CPU, Inductor's C++
    kernels. The compiled network enters its autocast itself (runtime.Autocast). The first pair of each size
    compiles (about a minute of the host's CPU, cached on disk by Inductor) and the second records the graphs, which
    later pairs of that size replay. The result keeps the network's attributes (max_disp, train(), eval())."""
    if not compile:
        return model
    on_cuda = torch.device(device).type == "cuda"
    return torch.compile(Autocast(model, device, amp), mode="reduce-overhead" if on_cuda else None)


@torch.no_grad()
def predict_disparity(model, left, right, amp="none"):
    """Disparity [B, H, W] (float32) for images [B, 3, H, W] of any size: padded to the network's
    multiple and cropped back. `amp` is a resolved mode ("none", "bf16" or "fp16"). `model` may be
    compile_for_inference's."""
    check_image_pair(left, right)  # before the padding can hide a difference
    left_padded, size = pad_to_multiple(left)
    right_padded, _ = pad_to_multiple(right)
    with autocast(left.device, amp):
        disparity = model(left_padded, right_padded)
    # a copy: a CUDA-graph replay's output lives in the graph's memory, which the next call overwrites
    return crop_to(disparity, size).to(torch.float32, copy=True)


def evaluate(model, dataset, device, max_disp, amp="none", limit=None, bands=DISPARITY_BANDS, progress=False):
    """metrics.PooledMetrics of `model` on the first `limit` items of `dataset`: over the labelled
    pixels (0 < gt < max_disp and the dataset's valid mask), EPE (= MAE), RMS, >1/2/3/5 px and
    KITTI's D1 (with D1-bg / D1-fg where the dataset has foreground maps, as KITTI 2015's obj_map),
    and EPE and >3 px in each band of `bands` that has pixels. Returns {} with no item."""
    was_training = model.training
    model.eval()
    count = len(dataset) if limit is None else min(limit, len(dataset))
    bar = progress_bar(count, "evaluating") if progress else None
    pooled = PooledMetrics(max_disp, bands)
    for index in range(count):
        left, right, gt, valid = dataset[index]
        pred = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu()
        pooled.update(pred, gt, valid, dataset.foreground(index) if hasattr(dataset, "foreground") else None)
        if bar is not None:
            bar.update()
    if bar is not None:
        bar.close()
    model.train(was_training)
    return pooled.compute()


def shift_test(model, device, amp="none", disparities=SHIFT_TEST_DISPARITIES, margin=32, progress=False,
               images=None):
    """The network on pure horizontal shifts of `images` ({name: [3, H, W]}; by default natural photographs,
    data.datasets.shift_test_photographs):
    for each disparity d, the signed error pred - d over the interior of every photograph (the left pixels
    at least `margin` px inside the image and d + margin px from its left edge, whose match is in the right
    view). A median away from zero is a sub-pixel bias at that d. Returns one dict per d:
    "d", "median" and "mean" signed error (px), "bad_1" (% of |error| > 1 px), "pixels", and "photographs"
    (the same figures per image)."""
    photographs = shift_test_photographs() if images is None else images
    bar = progress_bar(len(disparities) * len(photographs), "shift test") if progress else None
    rows = []
    for d in disparities:
        errors = {}
        for name, image in photographs.items():
            height, width = image.shape[-2:]  # predict_disparity crops its output back to the image's size
            if height <= 2 * margin:
                raise ValueError(f"images: {name} is {height} px high, which leaves no interior inside the "
                                 f"{margin} px margins")
            first = int(math.ceil(d)) + margin
            if first >= width - margin:
                raise ValueError(f"disparities: {d} px leaves no interior in a {width} px wide photograph")
            left, right = shifted_pair(image, d)
            pred = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu()
            errors[name] = (pred[margin:-margin, first:width - margin] - d).flatten().double()
            if bar is not None:
                bar.update()
        rows.append({"d": d, **_signed_error(torch.cat(list(errors.values()))),
                     "photographs": {name: _signed_error(error) for name, error in errors.items()}})
    if bar is not None:
        bar.close()
    return rows


def _signed_error(error):
    return {"median": error.median().item(), "mean": error.mean().item(),
            "bad_1": 100 * beyond(error.abs(), 1).double().mean().item(), "pixels": error.numel()}
