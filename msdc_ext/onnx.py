"""ONNX translations of the msdc_ext ops, built from standard ONNX operators only (opset 18, the
default domain), so that a network that calls them exports with `torch.onnx.export(..., dynamo=True)`
and runs in onnxruntime as it is, with no plugin (the tests check every op there). torchvision does
the same for its ops. Standard operators are what TensorRT's ONNX parser takes too, but no TensorRT
engine is built or run by the tests.

    import msdc_ext.onnx
    msdc_ext.onnx.export(net, (left, right), "net.onnx")        # dynamic batch, height and width
    torch.onnx.export(net, (left, right), "net.onnx", dynamo=True,
                      custom_translation_table=msdc_ext.onnx.TRANSLATIONS)    # or by hand

The formulation keeps the graph small and independent of the number of disparities D: the shift by
d of the right features is one Gather along W with an index [D, W] computed in the graph (w - d,
clamped at 0) and one Where with the mask w >= d. Unrolling the disparities into D Slice/Pad/Concat
steps, as the PyTorch loops do, would add thousands of nodes at D = 48, and a fixed index tensor
would fix W. Each translation is about twenty nodes whatever D, B, H and W, and those stay dynamic.
The ONNX graph computes what the op's definition says, so it builds the volumes that the fused
kernels avoid: `upsample_soft_argmin` is a trilinear Resize (PyTorch's half-pixel convention) then a
softmax, `concat_volume_conv3d` the volume then a Conv. An engine builder may fuse them again.
float16 and bfloat16 costs are regressed in float32, and their disparity is float32, as the
kernels do. Every argument the ops take has a translation; none is refused.

Needs the [onnx] extra (onnx, onnxscript, onnxruntime).
"""
import copy
import warnings

import torch
from torch import nn

from .data.io import write_atomically

try:
    import onnx
    import onnxruntime
    from onnx_ir import DataType
    from onnxscript import opset18 as op
except ImportError as error:  # raised when msdc_ext.onnx is imported, not when msdc_ext is
    raise ImportError(f"msdc_ext.onnx needs the [onnx] extra: pip install 'msdc_ext[onnx]' (or onnx onnxscript "
                      f"onnxruntime); {error}") from None

__all__ = ["TRANSLATIONS", "OPSET", "export", "export_msdcnet", "onnxruntime_difference"]

OPSET = 18
_REDUCED = (DataType.FLOAT16, DataType.BFLOAT16)


def _range(length):
    """0, 1, ..., length - 1 (int64) for a 1-element int64 length."""
    return op.Range(op.Constant(value_int=0), op.Squeeze(length), op.Constant(value_int=1))


def _shift_index_and_mask(features, max_disp):
    """(index [D, W]: max(w - d, 0), mask [D, 1, W]: w >= d) for features [B, C, H, W]."""
    columns = _range(op.Shape(features, start=3, end=4))
    disparities = op.Constant(value_ints=list(range(max_disp)))
    source = op.Sub(op.Unsqueeze(columns, [0]), op.Unsqueeze(disparities, [1]))
    zero = op.Constant(value_int=0)
    return op.Max(source, zero), op.Unsqueeze(op.GreaterOrEqual(source, zero), [1])


def _shifted(right, index):
    """right[b, c, h, max(w - d, 0)] as [B, C, D, H, W]."""
    return op.Transpose(op.Gather(right, index, axis=3), perm=[0, 1, 3, 2, 4])


def _zero_like(tensor):
    return op.CastLike(op.Constant(value_float=0.0), tensor)


def _cost_volume(left, right, max_disp: int, mask_left: bool = True):
    index, mask = _shift_index_and_mask(left, max_disp)
    zero = _zero_like(left)
    shifted = op.Where(mask, _shifted(right, index), zero)
    left_volume = op.Expand(op.Unsqueeze(left, [2]), op.Constant(value_ints=[1, 1, max_disp, 1, 1]))
    if mask_left:
        left_volume = op.Where(mask, left_volume, zero)
    return op.Concat(left_volume, shifted, axis=1)


def _gwc_volume(left, right, max_disp: int, groups: int):
    index, mask = _shift_index_and_mask(left, max_disp)
    product = op.Mul(op.Unsqueeze(left, [2]), _shifted(right, index))  # [B, C, D, H, W]
    shape = op.Shape(product)
    grouped = op.Concat(op.Slice(shape, [0], [1]), op.Constant(value_ints=[groups, -1]),
                        op.Slice(shape, [2], [5]), axis=0)  # [B, G, C/G, D, H, W]
    mean = op.ReduceMean(op.Reshape(product, grouped), op.Constant(value_ints=[2]), keepdims=0)
    return op.Where(mask, mean, _zero_like(mean))  # zero where w < d, whatever the features hold


def _in_float32(cost):
    """float16 and bfloat16 costs are upsampled and regressed in float32, as the kernels do: float16
    cannot hold 130.3 px to 0.1 px."""
    return op.Cast(cost, to=DataType.FLOAT) if cost.dtype in _REDUCED else cost


def _soft_argmin(cost, negate: bool = True):
    cost = _in_float32(cost)
    scores = op.Neg(cost) if negate else cost
    disparities = op.CastLike(_range(op.Shape(cost, start=1, end=2)), cost)
    weighted = op.Mul(op.Softmax(scores, axis=1), op.Reshape(disparities, op.Constant(value_ints=[1, -1, 1, 1])))
    axis = op.Constant(value_ints=[1])
    return op.ReduceSum(weighted, axis, keepdims=0), op.ReduceLogSumExp(scores, axis, keepdims=0)


def _upsample_soft_argmin(cost, scale: int = 4, negate: bool = True):
    # F.interpolate(mode="trilinear", align_corners=False) is ONNX's pytorch_half_pixel linear Resize
    scales = op.Constant(value_floats=[1.0, 1.0, float(scale), float(scale), float(scale)])
    volume = op.Resize(op.Unsqueeze(_in_float32(cost), [1]), None, scales, mode="linear",
                       coordinate_transformation_mode="pytorch_half_pixel")
    return _soft_argmin(op.Squeeze(volume, [1]), negate=negate)


def _concat_volume_conv3d(left, right, weight, max_disp: int, stride: int = 1, mask_left: bool = True):
    volume = _cost_volume(left, right, max_disp, mask_left=mask_left)
    return op.Conv(volume, weight, kernel_shape=[3, 3, 3], pads=[1] * 6, strides=[stride] * 3)


def _window_samples(signal, center, radius):
    """Samples [..., 2r + 1] of the signals [..., width] at center + k (center [..., 1], of the signals' leading
    shape or broadcast to it): the window's 2r + 2 taps by one GatherElements along the last axis of the signals
    padded with a zero tap, which every tap outside the signal reads (so a width of 0 works too), then
    interpolated."""
    width = op.Shape(signal, start=-1)
    # past these bounds every tap is outside the signal: clamping keeps the int64 cast in range
    low = op.CastLike(op.Constant(value_float=-float(radius + 2)), center)
    high = op.Add(op.CastLike(width, center), op.CastLike(op.Constant(value_float=float(radius + 1)), center))
    clamped = op.Min(op.Max(center, low), high)
    base = op.Floor(clamped)
    frac = op.Sub(clamped, base)
    offsets = op.Constant(value_ints=list(range(-radius, radius + 2)))
    taps = op.Add(op.Cast(base, to=DataType.INT64), offsets)
    inside = op.And(op.GreaterOrEqual(taps, op.Constant(value_int=0)), op.Less(taps, width))
    leading = op.Shape(signal, start=0, end=-1)
    index = op.Expand(op.Where(inside, taps, width), op.Concat(leading, op.Constant(value_ints=[1]), axis=0))
    padded = op.Pad(signal, op.Constant(value_ints=[0, 1]), None, op.Constant(value_ints=[-1]))
    values = op.GatherElements(padded, index, axis=-1)
    values = op.CastLike(values, frac)  # float16/bfloat16 levels are interpolated in float32
    first = op.Slice(values, [0], [2 * radius + 1], [-1])
    second = op.Slice(values, [1], [2 * radius + 2], [-1])
    samples = op.Add(first, op.Mul(frac, op.Sub(second, first)))
    nan = op.CastLike(op.Constant(value_float=float("nan")), samples)
    return op.Where(op.IsNaN(center), nan, samples)  # a NaN disparity samples NaN, as grid_sample does


def _lookup_level(level, disparity, level_index, radius):
    """Samples [B, H, W1, 2r + 1] of one level [B, H, W1, W_l] at (x - d) / 2^l + k."""
    columns = op.CastLike(_range(op.Shape(disparity, start=3, end=4)), disparity)
    center = op.Div(op.Sub(op.Reshape(columns, op.Constant(value_ints=[1, 1, 1, -1])), disparity),
                    op.CastLike(op.Constant(value_float=float(2**level_index)), disparity))
    return _window_samples(level, op.Transpose(center, perm=[0, 2, 3, 1]), radius)  # center [B, H, W1, 1]


def _corr_pyramid_lookup(pyramid, disparity, radius: int):
    samples = [_lookup_level(level, disparity, l, radius) for l, level in enumerate(pyramid)]
    out = op.Transpose(op.Concat(*samples, axis=3), perm=[0, 3, 1, 2])
    return op.CastLike(out, pyramid[0])


def _corr_lookup_on_the_fly(left, right_pyramid, disparity, radius: int):
    # each level's correlation by a MatMul, then the stored lookup: the graph holds the W1 x W_l rows that the
    # kernel avoids, which gathering C features per tap would exceed at RAFT-Stereo's C = 256
    scale = op.Reciprocal(op.Sqrt(op.CastLike(op.Shape(left, start=1, end=2), left)))  # 1 / sqrt(C)
    rows = op.Transpose(left, perm=[0, 2, 3, 1])  # [B, H, W1, C]
    pyramid = [op.Mul(op.MatMul(rows, op.Transpose(right, perm=[0, 2, 1, 3])), scale) for right in right_pyramid]
    return _corr_pyramid_lookup(pyramid, disparity, radius)


def _volume_pyramid_lookup(pyramid, disparity, radius: int, corr_pyramid, corr_disparity):
    # each level [B, C, D_l, H, W] as signals [B, C, H, W, D_l], sampled at d / 2^l + k: [B, C * (2r + 1), H, W],
    # then the level's correlation samples
    samples = []
    for l, level in enumerate(pyramid):
        center = op.Unsqueeze(op.Div(disparity, op.CastLike(op.Constant(value_float=float(2**l)), disparity)), [4])
        geometry = _window_samples(op.Transpose(level, perm=[0, 1, 3, 4, 2]), center, radius)  # [B, C, H, W, 2r+1]
        geometry = op.Transpose(geometry, perm=[0, 1, 4, 2, 3])
        shape = op.Concat(op.Shape(geometry, start=0, end=1), op.Constant(value_ints=[-1]),
                          op.Shape(geometry, start=3, end=5), axis=0)
        samples.append(op.CastLike(op.Reshape(geometry, shape), level))
        if corr_pyramid:
            corr = _lookup_level(corr_pyramid[l], corr_disparity, l, radius)
            samples.append(op.CastLike(op.Transpose(corr, perm=[0, 3, 1, 2]), level))
    return op.Concat(*samples, axis=1)


_ops = torch.ops.msdc_ext
# the custom_translation_table for torch.onnx.export(..., dynamo=True) of any network that uses the ops
TRANSLATIONS = {_ops.cost_volume.default: _cost_volume, _ops.gwc_volume.default: _gwc_volume,
                _ops.soft_argmin.default: _soft_argmin, _ops.upsample_soft_argmin.default: _upsample_soft_argmin,
                _ops.concat_volume_conv3d.default: _concat_volume_conv3d,
                _ops.corr_pyramid_lookup.default: _corr_pyramid_lookup,
                _ops.corr_lookup_on_the_fly.default: _corr_lookup_on_the_fly,
                _ops.volume_pyramid_lookup.default: _volume_pyramid_lookup}


def _dynamic_shapes(args, multiple):
    """Batch, height and width dynamic in every 4-D tensor argument ([B, C, H, W] images or
    features) and 5-D one ([B, C, D, H, W] volumes, whose depth is dynamic too), height and width
    shared between them and multiples of `multiple`."""
    batch = torch.export.Dim("batch")
    if multiple > 1:
        height, width = multiple * torch.export.Dim("height_blocks"), multiple * torch.export.Dim("width_blocks")
    else:
        height, width = torch.export.Dim("height"), torch.export.Dim("width")
    depth = torch.export.Dim("depth")

    def dims(arg):
        if isinstance(arg, torch.Tensor) and arg.dim() == 4:
            return {0: batch, 2: height, 3: width}
        if isinstance(arg, torch.Tensor) and arg.dim() == 5:
            return {0: batch, 2: depth, 3: height, 4: width}
        return None

    return tuple(dims(arg) for arg in args)


def export(model, args, path, dynamic=True, multiple=None, **options):
    """Exports `model` called on `args` (a tuple of tensors) to the ONNX file `path` with the ops'
    translations, checks the file with onnx.checker, and returns it as an onnx.ModelProto.

    dynamic: True makes batch, height and width dynamic in every 4-D tensor argument, height and
        width multiples of `multiple` (default: the model's `multiple` attribute, 32 for MSDCNet,
        else 1), with the examples' at least two multiples (torch.export fixes a size of one); False
        exports the sizes of `args`; anything else is torch.onnx.export's `dynamic_shapes`.
    options: more torch.onnx.export options, such as input_names and output_names.
    """
    if not isinstance(args, tuple):
        raise TypeError(f"args must be a tuple of the model's inputs, got {type(args).__name__}")
    if dynamic is True:
        multiple = multiple or getattr(model, "multiple", 1)
        bad = [tuple(arg.shape) for arg in args if isinstance(arg, torch.Tensor) and arg.dim() == 4
               and (arg.shape[2] % multiple or arg.shape[3] % multiple or min(arg.shape[2:]) < 2 * multiple)]
        if bad:  # torch.export fixes a dimension traced at one multiple
            raise ValueError(f"args: the example height and width must be multiples of {multiple} from "
                             f"{2 * multiple}, got {bad}")
        dynamic_shapes = _dynamic_shapes(args, multiple)
        # torch.export fixes a dimension of size 1 in the example: trace a batch of 1 as 2
        args = tuple(arg.expand(2, *arg.shape[1:]) if isinstance(arg, torch.Tensor) and arg.dim() == 4
                     and arg.shape[0] == 1 else arg for arg in args)
    else:
        dynamic_shapes = dynamic or None
    with warnings.catch_warnings():  # the inputs share their dimensions by design: the exporter says so
        warnings.filterwarnings("ignore", message="# The axis name")
        program = torch.onnx.export(model, args, dynamo=True, custom_translation_table=TRANSLATIONS,
                                    opset_version=OPSET, dynamic_shapes=dynamic_shapes, verbose=False, **options)
    def save_and_check(temporary):  # a file that fails the checker never takes path's place
        program.save(temporary)
        onnx.checker.check_model(onnx.load(temporary), full_check=True)

    write_atomically(str(path), save_and_check, suffix=".onnx")
    return onnx.load(str(path))


class _Float16(nn.Module):
    """A network in float16 between float32 images and a float32 disparity: an fp16 engine's interface."""

    def __init__(self, model):
        super().__init__()
        self.model = model.half()

    def forward(self, left, right):
        return self.model(left.half(), right.half()).float()


def export_msdcnet(model, path, height=384, width=1248, fp16=False):
    """An MSDCNet (eval mode, on the CPU) as the ONNX file `path`, traced at height x width: inputs
    "left" and "right" [B, 3, H, W] (float32 RGB in [0, 1]), output "disparity" [B, H, W] (float32), B,
    H and W dynamic (H and W multiples of 32; height and width multiples of 32 from 64). fp16 runs the network in
    float16 (a copy: `model` stays float32). Returns the onnx.ModelProto."""
    generator = torch.Generator().manual_seed(0)
    left, right = (torch.rand(1, 3, height, width, generator=generator) for _ in range(2))
    network = _Float16(copy.deepcopy(model)) if fp16 else model
    return export(network, (left, right), path, multiple=model.multiple, input_names=["left", "right"],
                  output_names=["disparity"])


def onnxruntime_difference(path, model, height=128, width=256, seed=0):
    """The largest |onnxruntime - PyTorch| disparity, in px, of the MSDC-Net file at `path` and
    `model` (float32, on the CPU) on one random pair of height x width."""
    generator = torch.Generator().manual_seed(seed)
    left, right = (torch.rand(1, 3, height, width, generator=generator) for _ in range(2))
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    (disparity,) = session.run(["disparity"], {"left": left.numpy(), "right": right.numpy()})
    with torch.no_grad():
        expected = model(left, right)
    return (torch.from_numpy(disparity) - expected).abs().max().item()
