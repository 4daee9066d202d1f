"""Fake (meta) kernels of the msdc_ext ops: output shapes and dtypes for torch.compile and torch.export.

Each fake runs the checks of its C++ kernel (csrc/checks.h, csrc/concat_volume_conv3d.h, csrc/corr_lookup.h,
csrc/volume_lookup.h, and the CUDA kernels' own size limits for CUDA tensors) in the same order and raises the same
message, so that a bad input fails alike in eager mode and while torch.compile traces. The helpers below mirror the
C++ helpers one to one. Left out: the limits the CUDA lookups check on their launch grids (2^31 - 1 blocks), which
only inputs of hundreds of GB reach.
"""
import torch

from .ops import MAX_LOOKUP_LEVELS, MAX_LOOKUP_RADIUS, _accumulation_dtype

_INT_MAX = 2**31 - 1
_SOFT_ARGMIN_BACKWARD_DISPARITY_CHUNK = 16  # kBackwardDisparityChunk of csrc/cuda/soft_argmin.cu

# c10's names, as the C++ messages print dtypes
_SCALAR_TYPE_NAMES = {
    torch.float32: "Float", torch.float64: "Double", torch.float16: "Half", torch.bfloat16: "BFloat16",
    torch.int64: "Long", torch.int32: "Int", torch.int16: "Short", torch.int8: "Char", torch.uint8: "Byte",
    torch.bool: "Bool", torch.complex64: "ComplexFloat", torch.complex128: "ComplexDouble",
}


def _dtype(dtype: torch.dtype) -> str:
    return _SCALAR_TYPE_NAMES.get(dtype, str(dtype).removeprefix("torch."))


def _sizes(shape) -> str:
    """Sizes as c10 prints an IntArrayRef: [2, 3, 4]."""
    return "[" + ", ".join(str(size) for size in shape) + "]"


def _check_floating(tensor, name):
    torch._check(tensor.dtype.is_floating_point,
                 lambda: f"{name} must be a floating-point tensor (float32, float64, float16 or bfloat16), got "
                         f"{_dtype(tensor.dtype)}")


# csrc/checks.h

def _check_cost_volume_inputs(left, right, max_disp):
    torch._check(left.dim() == 4, lambda: f"left must be a 4-D tensor [B, C, H, W], got {left.dim()}-D")
    torch._check(right.dim() == 4, lambda: f"right must be a 4-D tensor [B, C, H, W], got {right.dim()}-D")
    torch._check(left.shape == right.shape,
                 lambda: f"left and right must have the same shape, got {_sizes(left.shape)} and "
                         f"{_sizes(right.shape)}")
    torch._check(left.device == right.device,
                 lambda: f"left and right must be on the same device, got {left.device} and {right.device}")
    torch._check(left.dtype == right.dtype,
                 lambda: f"left and right must have the same dtype, got {_dtype(left.dtype)} and "
                         f"{_dtype(right.dtype)}")
    _check_floating(left, "left")
    torch._check(max_disp > 0, lambda: f"max_disp must be a positive integer, got {max_disp}")


def _check_gwc_volume_inputs(left, right, max_disp, groups):
    _check_cost_volume_inputs(left, right, max_disp)
    torch._check(groups > 0, lambda: f"groups must be a positive integer, got {groups}")
    torch._check(left.shape[1] % groups == 0,
                 lambda: f"groups must divide the channels: {left.shape[1]} channels, {groups} groups")


def _check_gwc_volume_grad(grad, left, right):
    _check_cost_volume_inputs(left, right, 1)
    torch._check(grad.dim() == 5 and grad.shape[0] == left.shape[0] and grad.shape[3] == left.shape[2]
                 and grad.shape[4] == left.shape[3] and grad.shape[1] > 0 and left.shape[1] % grad.shape[1] == 0,
                 lambda: f"grad_volume must be [B, G, D, H, W] with G dividing C for features {_sizes(left.shape)}, "
                         f"got {_sizes(grad.shape)}")
    torch._check(grad.dtype == left.dtype and grad.device == left.device,
                 lambda: "grad_volume must match the features' dtype and device")


def _check_cost_volume_grad(grad):
    torch._check(grad.dim() == 5 and grad.shape[1] % 2 == 0,
                 lambda: f"grad_volume must be a 5-D tensor [B, 2C, D, H, W], got {_sizes(grad.shape)}")
    _check_floating(grad, "grad_volume")


def _check_soft_argmin_input(cost):
    torch._check(cost.dim() == 4, lambda: f"cost must be a 4-D tensor [B, D, H, W], got {cost.dim()}-D")
    torch._check(cost.shape[1] > 0,
                 lambda: f"cost must have at least one disparity (dim 1), got shape {_sizes(cost.shape)}")
    _check_floating(cost, "cost")


def _check_soft_argmin_statistics(grad, cost, disparity, logsumexp, op_name):
    stat_type = _accumulation_dtype(cost.dtype)
    for tensor in (grad, disparity, logsumexp):
        torch._check(tensor.device == cost.device, lambda: f"{op_name} backward tensors must be on {cost.device}")
        torch._check(tensor.dtype == stat_type,
                     lambda tensor=tensor: f"grad_disparity, disparity and logsumexp must be {_dtype(stat_type)} for "
                                           f"a {_dtype(cost.dtype)} cost, got {_dtype(tensor.dtype)}")


def _check_soft_argmin_backward_inputs(grad, cost, disparity, logsumexp):
    _check_soft_argmin_input(cost)
    pixels = (cost.shape[0], cost.shape[2], cost.shape[3])
    for name, tensor in (("grad_disparity", grad), ("disparity", disparity), ("logsumexp", logsumexp)):
        torch._check(tuple(tensor.shape) == pixels,
                     lambda name=name, tensor=tensor: f"{name} must have shape {_sizes(pixels)}, got "
                                                      f"{_sizes(tensor.shape)}")
    _check_soft_argmin_statistics(grad, cost, disparity, logsumexp, "soft_argmin")


def _check_upsample_soft_argmin_inputs(cost, scale):
    _check_soft_argmin_input(cost)
    torch._check(scale >= 1, lambda: f"scale must be a positive integer, got {scale}")


def _check_upsample_soft_argmin_cuda_sizes(cost, scale):
    if cost.device.type == "cuda":
        torch._check(all(size * scale <= _INT_MAX for size in cost.shape[1:]),
                     lambda: "upsample_soft_argmin on CUDA supports upsampled sizes up to 2^31 - 1")


def _check_upsample_soft_argmin_backward_inputs(grad, cost, disparity, logsumexp, scale):
    _check_upsample_soft_argmin_inputs(cost, scale)
    pixels = (cost.shape[0], scale * cost.shape[2], scale * cost.shape[3])
    stat_type = _accumulation_dtype(cost.dtype)
    for tensor in (grad, disparity, logsumexp):
        torch._check(tuple(tensor.shape) == pixels,
                     lambda tensor=tensor: f"grad_disparity, disparity and logsumexp must have shape "
                                           f"{_sizes(pixels)}, got {_sizes(tensor.shape)}")
        torch._check(tensor.device == cost.device,
                     lambda: f"upsample_soft_argmin backward tensors must be on {cost.device}")
        torch._check(tensor.dtype == stat_type,
                     lambda tensor=tensor: f"grad_disparity, disparity and logsumexp must be {_dtype(stat_type)} for "
                                           f"a {_dtype(cost.dtype)} cost, got {_dtype(tensor.dtype)}")


def _check_volume_cuda_sizes(tensor, H, W, channels, max_disp, op_name, channels_name, nonempty):
    """The CUDA volume kernels index a plane, the channels and the disparities in int (checked where they have work:
    an empty output returns first)."""
    if tensor.device.type == "cuda" and nonempty:
        torch._check(H * W <= _INT_MAX and channels <= _INT_MAX and max_disp <= _INT_MAX,
                     lambda: f"{op_name} on CUDA supports H * W, {channels_name} and max_disp up to 2^31 - 1")


# csrc/concat_volume_conv3d.h

def _check_concat_volume_conv3d(left, right, weight, max_disp, stride):
    _check_cost_volume_inputs(left, right, max_disp)
    torch._check(weight.dim() == 5,
                 lambda: f"weight must be a 5-D tensor [F, 2C, 3, 3, 3] (nn.Conv3d's layout), got {weight.dim()}-D")
    torch._check(weight.shape[1] == 2 * left.shape[1] and tuple(weight.shape[2:]) == (3, 3, 3),
                 lambda: f"weight must be [F, 2C, 3, 3, 3] with 2C = {2 * left.shape[1]} for features of "
                         f"{left.shape[1]} channels, got {_sizes(weight.shape)}")
    torch._check(weight.dtype == left.dtype and weight.device == left.device,
                 lambda: f"weight must have the features' dtype and device ({_dtype(left.dtype)} on {left.device}), "
                         f"got {_dtype(weight.dtype)} on {weight.device}")
    torch._check(0 < stride <= _INT_MAX, lambda: f"stride must be an integer in [1, 2^31 - 1], got {stride}")
    torch._check(left.shape[1] > 0 and weight.shape[0] > 0,
                 lambda: "the features and the weight need at least one channel")
    torch._check(left.shape[2] > 0 and left.shape[3] > 0,
                 lambda: f"left and right must have a height and width of at least 1, got {_sizes(left.shape)}")
    B, _, H, W = left.shape
    return [B, weight.shape[0], *((n - 1) // stride + 1 for n in (max_disp, H, W))]


# csrc/corr_lookup.h

def _check_lookup_radius_and_levels(radius, levels, name):
    torch._check(0 <= radius <= MAX_LOOKUP_RADIUS,
                 lambda: f"radius must be an integer in [0, {MAX_LOOKUP_RADIUS}], got {radius}")
    torch._check(1 <= levels <= MAX_LOOKUP_LEVELS,
                 lambda: f"{name} must have 1 to {MAX_LOOKUP_LEVELS} levels, got {levels}")


def _check_lookup_disparity(disparity, like, B, H, W1, name="disparity", width="W1"):
    torch._check(disparity.dim() == 4 and tuple(disparity.shape) == (B, 1, H, W1),
                 lambda: f"{name} must be [B, 1, H, {width}] = [{B}, 1, {H}, {W1}], got {_sizes(disparity.shape)}")
    torch._check(disparity.device == like.device, lambda: f"{name} must be on {like.device}, got {disparity.device}")
    accumulation = _accumulation_dtype(like.dtype)
    torch._check(disparity.dtype == accumulation,
                 lambda: f"{name} must be {_dtype(accumulation)} for {_dtype(like.dtype)} levels, got "
                         f"{_dtype(disparity.dtype)} (the msdc_ext functions convert it)")


def _check_level_like_first(level, first, l, name):
    torch._check(level.dtype == first.dtype and level.device == first.device,
                 lambda: f"{name}'s levels must share one dtype and device, got {_dtype(level.dtype)} on "
                         f"{level.device} at level {l} and {_dtype(first.dtype)} on {first.device} at level 0")
    _check_floating(level, name)


def _check_lookup_levels(levels, name, fixed_1, fixed_2):
    first = levels[0]
    for l, level in enumerate(levels):
        torch._check(level.dim() == 4, lambda level=level, l=l: f"{name}[{l}] must be a 4-D tensor, got "
                                                                f"{level.dim()}-D")
        torch._check(level.shape[0] == first.shape[0] and level.shape[1] == fixed_1 and level.shape[2] == fixed_2,
                     lambda level=level, l=l: f"{name}[{l}] must be [{first.shape[0]}, {fixed_1}, {fixed_2}, W_l], "
                                              f"got {_sizes(level.shape)}")
        _check_level_like_first(level, first, l, name)


def _check_corr_pyramid_lookup(pyramid, disparity, radius):
    _check_lookup_radius_and_levels(radius, len(pyramid), "pyramid")
    first = pyramid[0]
    torch._check(first.dim() == 4, lambda: f"pyramid[0] must be a 4-D tensor [B, H, W1, W2], got {first.dim()}-D")
    _check_lookup_levels(pyramid, "pyramid", first.shape[1], first.shape[2])
    B, H, W1, _ = first.shape
    _check_lookup_disparity(disparity, first, B, H, W1)
    return B, H, W1


def _check_corr_lookup_on_the_fly(left, right_pyramid, disparity, radius):
    torch._check(left.dim() == 4, lambda: f"left must be a 4-D tensor [B, C, H, W1], got {left.dim()}-D")
    _check_floating(left, "left")
    torch._check(left.shape[1] > 0, lambda: f"left must have at least one channel, got {_sizes(left.shape)}")
    _check_lookup_radius_and_levels(radius, len(right_pyramid), "right_pyramid")
    _check_lookup_levels(right_pyramid, "right_pyramid", left.shape[1], left.shape[2])
    first = right_pyramid[0]
    torch._check(first.shape[0] == left.shape[0],
                 lambda: f"right_pyramid[0] must have left's batch {left.shape[0]}, got {_sizes(first.shape)}")
    torch._check(first.dtype == left.dtype and first.device == left.device,
                 lambda: f"right_pyramid must have left's dtype and device ({_dtype(left.dtype)} on {left.device}), "
                         f"got {_dtype(first.dtype)} on {first.device}")
    B, _, H, W1 = left.shape
    _check_lookup_disparity(disparity, left, B, H, W1)
    return B, H, W1


def _check_lookup_grad(grad, disparity, B, channels, H, W1):
    torch._check(grad.dim() == 4 and tuple(grad.shape) == (B, channels, H, W1),
                 lambda: f"grad must be [B, levels * (2 * radius + 1), H, W1] = [{B}, {channels}, {H}, {W1}], got "
                         f"{_sizes(grad.shape)}")
    torch._check(grad.device == disparity.device, lambda: f"grad must be on {disparity.device}, got {grad.device}")
    _check_floating(grad, "grad")


def _check_lookup_levels_backward(grad, disparity, widths, radius):
    _check_lookup_radius_and_levels(radius, len(widths), "widths")
    for width in widths:
        torch._check(width >= 0, lambda: f"widths must be >= 0, got {_sizes(widths)}")
    torch._check(disparity.dim() == 4,
                 lambda: f"disparity must be a 4-D tensor [B, 1, H, W1], got {disparity.dim()}-D")
    B, _, H, W1 = disparity.shape
    _check_lookup_grad(grad, disparity, B, len(widths) * (2 * radius + 1), H, W1)
    _check_lookup_disparity(disparity, grad, B, H, W1)
    return B, H, W1


# csrc/volume_lookup.h

def _check_volume_levels(pyramid):
    first = pyramid[0]
    torch._check(first.dim() == 5, lambda: f"pyramid[0] must be a 5-D tensor [B, C, D, H, W], got {first.dim()}-D")
    B, C, _, H, W = first.shape
    for l, level in enumerate(pyramid):
        torch._check(level.dim() == 5 and level.shape[0] == B and level.shape[1] == C and level.shape[3] == H
                     and level.shape[4] == W,
                     lambda level=level, l=l: f"pyramid[{l}] must be [{B}, {C}, D_l, {H}, {W}], got "
                                              f"{_sizes(level.shape)}")
        _check_level_like_first(level, first, l, "pyramid")


def _check_corr_levels(corr_pyramid, like, B, H, W, levels):
    torch._check(len(corr_pyramid) == levels,
                 lambda: f"corr_pyramid must have pyramid's {levels} levels, got {len(corr_pyramid)}")
    for l, level in enumerate(corr_pyramid):
        torch._check(level.dim() == 4 and tuple(level.shape[:3]) == (B, H, W),
                     lambda level=level, l=l: f"corr_pyramid[{l}] must be [{B}, {H}, {W}, W_l], got "
                                              f"{_sizes(level.shape)}")
        torch._check(level.dtype == like.dtype and level.device == like.device,
                     lambda level=level, l=l: f"corr_pyramid must have pyramid's dtype and device "
                                              f"({_dtype(like.dtype)} on {like.device}), got {_dtype(level.dtype)} on "
                                              f"{level.device} at level {l}")


def _check_volume_lookup_disparities(disparity, corr_disparity, like, B, H, W, corr):
    _check_lookup_disparity(disparity, like, B, H, W, "disparity", "W")
    if corr:
        torch._check(corr_disparity is not None, lambda: "corr_disparity must be given with a correlation pyramid")
        _check_lookup_disparity(corr_disparity, like, B, H, W, "corr_disparity", "W")
    else:
        torch._check(corr_disparity is None, lambda: "corr_disparity is given without a correlation pyramid")


def _check_volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity):
    _check_lookup_radius_and_levels(radius, len(pyramid), "pyramid")
    _check_volume_levels(pyramid)
    B, C, _, H, W = pyramid[0].shape
    corr = len(corr_pyramid) > 0
    if corr:
        _check_corr_levels(corr_pyramid, pyramid[0], B, H, W, len(pyramid))
    _check_volume_lookup_disparities(disparity, corr_disparity, pyramid[0], B, H, W, corr)
    samples = 2 * radius + 1
    return B, len(pyramid) * (C * samples + (samples if corr else 0)), H, W


def _check_volume_lookup_grad(grad, disparity, shape, corr):
    B, channels, H, W = shape
    torch._check(grad.dim() == 4 and tuple(grad.shape) == (B, channels, H, W),
                 lambda: f"grad must be [B, levels * (C + {1 if corr else 0}) * (2 * radius + 1), H, W] = "
                         f"[{B}, {channels}, {H}, {W}], got {_sizes(grad.shape)}")
    torch._check(grad.device == disparity.device, lambda: f"grad must be on {disparity.device}, got {grad.device}")
    _check_floating(grad, "grad")


def _check_volume_lookup_levels_backward(grad, disparity, corr_disparity, depths, corr_widths, radius):
    _check_lookup_radius_and_levels(radius, len(depths), "depths")
    for depth in depths:
        torch._check(depth >= 0, lambda: f"depths must be >= 0, got {_sizes(depths)}")
    for width in corr_widths:
        torch._check(width >= 0, lambda: f"corr_widths must be >= 0, got {_sizes(corr_widths)}")
    torch._check(len(corr_widths) == 0 or len(corr_widths) == len(depths),
                 lambda: f"corr_widths must be empty or have one width per level ({len(depths)}), got "
                         f"{_sizes(corr_widths)}")
    torch._check(disparity.dim() == 4, lambda: f"disparity must be a 4-D tensor [B, 1, H, W], got {disparity.dim()}-D")
    torch._check(grad.dim() == 4, lambda: f"grad must be a 4-D tensor [B, channels, H, W], got {grad.dim()}-D")
    levels, samples, corr = len(depths), 2 * radius + 1, len(corr_widths) > 0
    per_level = grad.shape[1] // levels - (samples if corr else 0)
    torch._check(grad.shape[1] % levels == 0 and per_level >= 0 and per_level % samples == 0,
                 lambda: f"grad must have levels * (C + {1 if corr else 0}) * (2 * radius + 1) channels for {levels} "
                         f"levels and radius {radius}, got {_sizes(grad.shape)}")
    B, _, H, W = disparity.shape
    C = per_level // samples
    _check_volume_lookup_grad(grad, disparity, (B, levels * (C * samples + (samples if corr else 0)), H, W), corr)
    _check_volume_lookup_disparities(disparity, corr_disparity, grad, B, H, W, corr)
    return B, C, H, W


# The fakes

@torch.library.register_fake("msdc_ext::cost_volume")
def _cost_volume_fake(left, right, max_disp, *, mask_left=True):
    _check_cost_volume_inputs(left, right, max_disp)
    B, C, H, W = left.shape
    _check_volume_cuda_sizes(left, H, W, 2 * C, max_disp, "cost_volume", "2C", B * C * max_disp * H * W > 0)
    return left.new_empty((B, 2 * C, max_disp, H, W))


@torch.library.register_fake("msdc_ext::_cost_volume_backward")
def _cost_volume_backward_fake(grad_volume, mask_left):
    _check_cost_volume_grad(grad_volume)
    B, C2, D, H, W = grad_volume.shape
    _check_volume_cuda_sizes(grad_volume, H, W, C2, D, "cost_volume", "2C", B * C2 * H * W > 0 and D > 0)
    return grad_volume.new_empty((B, C2 // 2, H, W)), grad_volume.new_empty((B, C2 // 2, H, W))


@torch.library.register_fake("msdc_ext::gwc_volume")
def _gwc_volume_fake(left, right, max_disp, groups):
    _check_gwc_volume_inputs(left, right, max_disp, groups)
    B, C, H, W = left.shape
    _check_volume_cuda_sizes(left, H, W, C, max_disp, "gwc_volume", "C", B * groups * max_disp * H * W > 0)
    return left.new_empty((B, groups, max_disp, H, W))


@torch.library.register_fake("msdc_ext::_gwc_volume_backward")
def _gwc_volume_backward_fake(grad_volume, left, right):
    _check_gwc_volume_grad(grad_volume, left, right)
    B, C, H, W = left.shape
    D = grad_volume.shape[2]
    _check_volume_cuda_sizes(left, H, W, C, D, "gwc_volume", "C", B * C * H * W > 0 and D > 0)
    return left.new_empty(left.shape), right.new_empty(right.shape)


@torch.library.register_fake("msdc_ext::soft_argmin")
def _soft_argmin_fake(cost, *, negate=True):
    _check_soft_argmin_input(cost)
    if cost.device.type == "cuda":
        torch._check(cost.shape[1] <= _INT_MAX, lambda: "cost: at most 2^31 - 1 disparities")
    B, _, H, W = cost.shape
    dtype = _accumulation_dtype(cost.dtype)
    return cost.new_empty((B, H, W), dtype=dtype), cost.new_empty((B, H, W), dtype=dtype)


@torch.library.register_fake("msdc_ext::_soft_argmin_backward")
def _soft_argmin_backward_fake(grad_disparity, cost, disparity, logsumexp, negate):
    _check_soft_argmin_backward_inputs(grad_disparity, cost, disparity, logsumexp)
    if cost.device.type == "cuda":
        torch._check(cost.shape[1] <= 65535 * _SOFT_ARGMIN_BACKWARD_DISPARITY_CHUNK,
                     lambda: "cost: too many disparities for CUDA")
    return cost.new_empty(cost.shape)


@torch.library.register_fake("msdc_ext::upsample_soft_argmin")
def _upsample_soft_argmin_fake(cost, scale=4, *, negate=True):
    _check_upsample_soft_argmin_inputs(cost, scale)
    _check_upsample_soft_argmin_cuda_sizes(cost, scale)
    B, _, H, W = cost.shape
    dtype = _accumulation_dtype(cost.dtype)
    shape = (B, scale * H, scale * W)
    return cost.new_empty(shape, dtype=dtype), cost.new_empty(shape, dtype=dtype)


@torch.library.register_fake("msdc_ext::_upsample_soft_argmin_backward")
def _upsample_soft_argmin_backward_fake(grad_disparity, cost, disparity, logsumexp, scale, negate):
    _check_upsample_soft_argmin_backward_inputs(grad_disparity, cost, disparity, logsumexp, scale)
    _check_upsample_soft_argmin_cuda_sizes(cost, scale)
    return cost.new_empty(cost.shape)


@torch.library.register_fake("msdc_ext::concat_volume_conv3d")
def _concat_volume_conv3d_fake(left, right, weight, max_disp, *, stride=1, mask_left=True):
    return left.new_empty(_check_concat_volume_conv3d(left, right, weight, max_disp, stride))


@torch.library.register_fake("msdc_ext::_concat_volume_conv3d_backward")
def _concat_volume_conv3d_backward_fake(grad, left, right, weight, max_disp, stride, mask_left):
    shape = _check_concat_volume_conv3d(left, right, weight, max_disp, stride)
    torch._check(grad.dim() == 5 and list(grad.shape) == shape,
                 lambda: f"grad must be [B, F, D_out, H_out, W_out] = {_sizes(shape)}, got {_sizes(grad.shape)}")
    torch._check(grad.dtype == left.dtype and grad.device == left.device,
                 lambda: f"grad must have the features' dtype and device ({_dtype(left.dtype)} on {left.device}), "
                         f"got {_dtype(grad.dtype)} on {grad.device}")
    return left.new_empty(left.shape), right.new_empty(right.shape), weight.new_empty(weight.shape)


@torch.library.register_fake("msdc_ext::corr_pyramid_lookup")
def _corr_pyramid_lookup_fake(pyramid, disparity, radius):
    B, H, W1 = _check_corr_pyramid_lookup(pyramid, disparity, radius)
    return pyramid[0].new_empty((B, len(pyramid) * (2 * radius + 1), H, W1))


@torch.library.register_fake("msdc_ext::_corr_pyramid_lookup_backward")
def _corr_pyramid_lookup_backward_fake(grad, disparity, widths, radius):
    B, H, W1 = _check_lookup_levels_backward(grad, disparity, widths, radius)
    return [grad.new_empty((B, H, W1, width)) for width in widths]


@torch.library.register_fake("msdc_ext::_corr_pyramid_lookup_disparity_backward")
def _corr_pyramid_lookup_disparity_backward_fake(grad, pyramid, disparity, radius):
    B, H, W1 = _check_corr_pyramid_lookup(pyramid, disparity, radius)
    _check_lookup_grad(grad, disparity, B, len(pyramid) * (2 * radius + 1), H, W1)
    torch._check(grad.dtype == pyramid[0].dtype, lambda: "grad must have the pyramid's dtype")
    return disparity.new_empty(disparity.shape)


@torch.library.register_fake("msdc_ext::corr_lookup_on_the_fly")
def _corr_lookup_on_the_fly_fake(left, right_pyramid, disparity, radius):
    B, H, W1 = _check_corr_lookup_on_the_fly(left, right_pyramid, disparity, radius)
    return left.new_empty((B, len(right_pyramid) * (2 * radius + 1), H, W1))


@torch.library.register_fake("msdc_ext::_corr_lookup_on_the_fly_disparity_backward")
def _corr_lookup_on_the_fly_disparity_backward_fake(grad, left, right_pyramid, disparity, radius):
    B, H, W1 = _check_corr_lookup_on_the_fly(left, right_pyramid, disparity, radius)
    _check_lookup_grad(grad, disparity, B, len(right_pyramid) * (2 * radius + 1), H, W1)
    torch._check(grad.dtype == left.dtype, lambda: "grad must have left's dtype")
    return disparity.new_empty(disparity.shape)


@torch.library.register_fake("msdc_ext::volume_pyramid_lookup")
def _volume_pyramid_lookup_fake(pyramid, disparity, radius, corr_pyramid, corr_disparity):
    shape = _check_volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity)
    return pyramid[0].new_empty(shape)


@torch.library.register_fake("msdc_ext::_volume_pyramid_lookup_backward")
def _volume_pyramid_lookup_backward_fake(grad, disparity, corr_disparity, depths, corr_widths, radius):
    B, C, H, W = _check_volume_lookup_levels_backward(grad, disparity, corr_disparity, depths, corr_widths, radius)
    return [grad.new_empty((B, C, depth, H, W)) for depth in depths] + \
        [grad.new_empty((B, H, W, width)) for width in corr_widths]


@torch.library.register_fake("msdc_ext::_volume_pyramid_lookup_disparity_backward")
def _volume_pyramid_lookup_disparity_backward_fake(grad, pyramid, disparity, radius, corr_pyramid, corr_disparity):
    shape = _check_volume_pyramid_lookup(pyramid, disparity, radius, corr_pyramid, corr_disparity)
    _check_volume_lookup_grad(grad, disparity, shape, len(corr_pyramid) > 0)
    torch._check(grad.dtype == pyramid[0].dtype, lambda: "grad must have the pyramid's dtype")
    grads = [disparity.new_empty(disparity.shape)]
    if corr_pyramid:
        grads.append(corr_disparity.new_empty(corr_disparity.shape))
    return grads
