"""Public stereo ops, their fake (meta) kernels and autograd formulas.

The schemas and the CPU/CUDA kernels live in csrc/; this module makes them usable from
Python: typed wrappers with shapes in their docstrings, nn.Module forms, fake kernels for
torch.compile, and backward formulas that call the separate backward ops.
"""
import functools
import math

import torch
from torch import Tensor, nn

__all__ = ["cost_volume", "gwc_volume", "correlation_volume", "soft_argmin", "upsample_soft_argmin",
           "concat_volume_conv3d", "corr_pyramid_1d", "feature_pyramid_1d", "corr_pyramid_lookup",
           "corr_lookup_on_the_fly", "CostVolume", "GwcVolume", "SoftArgmin", "UpsampleSoftArgmin"]

_ops = torch.ops.msdc_ext


# Wrong types are TypeErrors named here, before the op: None where a tensor goes, and bool where
# an int goes (Python takes True for 1). Values (a max_disp of 0, a 3-D tensor) are checked by
# the kernels, so that torch.ops.msdc_ext.* reject them too.
def _check_tensors(**tensors):
    for name, value in tensors.items():
        if not isinstance(value, Tensor):
            raise TypeError(f"{name} must be a Tensor, got {'None' if value is None else type(value).__name__}")


def _check_not_bool(**values):
    for name, value in values.items():
        if isinstance(value, bool):
            raise TypeError(f"{name} must be an int, got the bool {value}")


def _check_positive_int(name, value):
    """The nn.Module forms check their arguments when they are built."""
    if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
        raise ValueError(f"{name} must be a positive int, got {value!r}")


def cost_volume(left: Tensor, right: Tensor, max_disp: int, *, mask_left: bool = True) -> Tensor:
    """Concatenation cost volume (GC-Net, PSMNet, MSDC-Net).

    Args:
        left, right: features ``[B, C, H, W]`` of the left and right views, same dtype and device.
        max_disp: number of disparities D (a positive int). A left pixel (h, w) matches right
            pixel (h, w - d) for 0 <= d < D. D may exceed W: disparities d >= W match nothing,
            and their planes are zero.
        mask_left: zero the left half where w < d, as PSMNet, GwcNet and GC-Net do. With
            ``False`` the left features are kept everywhere (FoundationStereo, Fast-ACVNet).

    Returns:
        ``[B, 2C, D, H, W]``: ``out[:, :C, d, h, w] = left[:, :, h, w]`` and
        ``out[:, C:, d, h, w] = right[:, :, h, w - d]``, zero where w < d.
        The backward is a gather, so gradients are bitwise deterministic.
    """
    _check_tensors(left=left, right=right)
    _check_not_bool(max_disp=max_disp)
    return _ops.cost_volume(left, right, max_disp, mask_left=mask_left)


def gwc_volume(left: Tensor, right: Tensor, max_disp: int, groups: int) -> Tensor:
    """Group-wise correlation volume (GwcNet).

    Args:
        left, right: features ``[B, C, H, W]``; ``groups`` must divide C.
        max_disp: number of disparities D (a positive int; D > W is allowed, as for cost_volume).
        groups: number of channel groups G (a positive int).

    Returns:
        ``[B, G, D, H, W]``: ``out[:, g, d, h, w]`` is the mean over group g's C/G channels of
        ``left[:, c, h, w] * right[:, c, h, w - d]``, and 0 where w < d. Deterministic backward.
    """
    _check_tensors(left=left, right=right)
    _check_not_bool(max_disp=max_disp, groups=groups)
    return _ops.gwc_volume(left, right, max_disp, groups)


def correlation_volume(left: Tensor, right: Tensor, max_disp: int) -> Tensor:
    """Correlation volume (DispNetC-style, mean over channels): ``gwc_volume`` with one group,
    ``[B, C, H, W] x 2 -> [B, D, H, W]``."""
    return gwc_volume(left, right, max_disp, 1).squeeze(1)


def soft_argmin(cost: Tensor, *, negate: bool = True) -> Tensor:
    """Soft-argmin disparity regression, ``sum_d d * softmax(-cost)_d`` (MSDC-Net eq. 1).

    Args:
        cost: ``[B, D, H, W]`` matching costs.
        negate: ``True`` takes the softmax of ``-cost`` (GC-Net, MSDC-Net); ``False`` of
            ``cost`` (PSMNet, GwcNet, whose volumes hold similarities).

    Returns:
        ``[B, H, W]`` disparity, float32 for float16/bfloat16 costs (fp16 cannot hold 130.3 px
        to 0.1 px) and the cost's dtype otherwise. The probability volume is never stored:
        autograd keeps the cost and a per-pixel log-sum-exp. A +inf score takes all the
        probability (shared among ties), a pixel whose scores are all -inf gets the uniform
        distribution, and NaN propagates.
    """
    _check_tensors(cost=cost)
    return _ops.soft_argmin(cost, negate=negate)[0]


def upsample_soft_argmin(cost: Tensor, scale: int = 4, *, negate: bool = True) -> Tensor:
    """Trilinear upsampling of a low-resolution cost by ``scale`` in (D, H, W), then soft-argmin:
    the head of PSMNet, GwcNet and MSDC-Net, fused.

    It equals ``soft_argmin(F.interpolate(cost[:, None], size=(s*D', s*H', s*W'), mode="trilinear",
    align_corners=False)[:, 0], negate=negate)`` but never builds the ``[B, sD', sH', sW']`` volume,
    neither forward nor backward (a deterministic gather).

    Args:
        cost: ``[B, D', H', W']``.
        scale: integer upsampling factor s (>= 1).

    Returns:
        ``[B, sH', sW']`` disparity in full-resolution units (0 <= d < sD'), float32 for
        float16/bfloat16 costs.
    """
    _check_tensors(cost=cost)
    _check_not_bool(scale=scale)
    return _ops.upsample_soft_argmin(cost, scale, negate=negate)[0]


def concat_volume_conv3d(left: Tensor, right: Tensor, weight: Tensor, max_disp: int, *, stride: int = 1,
                         mask_left: bool = True) -> Tensor:
    """The first 3D conv of a concatenation-volume network, without the volume.

    Equals ``F.conv3d(cost_volume(left, right, max_disp, mask_left=mask_left), weight, stride=stride,
    padding=1)``, the volume's zero padding at d < 0 and d >= D and its mask included, but never
    builds the ``[B, 2C, D, H, W]`` volume: each 3x3x3 tap reads the same left plane at every
    disparity and the same right plane shifted by it, so the op runs 3x1 convs of each view once
    (a factor D fewer operations than the conv3d) and gathers their 18 shifted planes into each
    output element. The backward gathers too (no float atomics), then takes the 3x1 convs'
    gradients from ATen: on CUDA that is cuDNN, which is bitwise deterministic only under
    ``torch.backends.cudnn.deterministic = True``, as conv3d is.

    Args:
        left, right: features ``[B, C, H, W]``.
        weight: ``[F, 2C, 3, 3, 3]``, the layout of ``nn.Conv3d(2C, F, 3, bias=False).weight``.
        max_disp: number of disparities D of the volume (a positive int).
        stride: the conv's stride, the same in D, H and W.
        mask_left: as in :func:`cost_volume`.

    Returns:
        ``[B, F, D_out, H_out, W_out]`` with ``n_out = (n - 1) // stride + 1``, in the inputs' dtype
        (float16/bfloat16 inputs are convolved and summed in float32).
    """
    _check_tensors(left=left, right=right, weight=weight)
    _check_not_bool(max_disp=max_disp, stride=stride)
    return _ops.concat_volume_conv3d(left, right, weight, max_disp, stride=stride, mask_left=mask_left)


def _pool_by_two_along_width(tensor: Tensor) -> Tensor:
    """Average pooling by 2 along the last dimension (an odd last column is dropped), as RAFT-Stereo's
    avg_pool2d([1, 2]) pools; a row of one column pools to none. Written as a reshape, so that an exported graph
    pools any width alike."""
    pairs = tensor.shape[-1] // 2
    return tensor[..., : 2 * pairs].unflatten(-1, (pairs, 2)).mean(-1)


def _check_levels(levels: int) -> None:
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ValueError(f"levels must be a positive int, got {levels!r}")


def corr_pyramid_1d(left: Tensor, right: Tensor, levels: int) -> list[Tensor]:
    """The 1-D all-pairs correlation pyramid of RAFT-Stereo's ``CorrBlock1D``, for :func:`corr_pyramid_lookup`.

    Args:
        left, right: features ``[B, C, H, W1]`` and ``[B, C, H, W2]``.
        levels: the number of levels L.

    Returns:
        ``levels`` tensors ``[B, H, W1, W2_l]``: level 0 is ``sum_c left[b, c, h, x] * right[b, c, h, u] / sqrt(C)``
        (a batched matrix product), level l the average pooling by 2 along the last dimension of level l - 1
        (``W2_l = W2_(l-1) // 2``). RAFT-Stereo divides by a float32 ``sqrt(C)``; in float64 that differs from
        this exact one by about 2e-8 relative.
    """
    _check_tensors(left=left, right=right)
    _check_levels(levels)
    if left.dim() != 4 or right.dim() != 4 or left.shape[:3] != right.shape[:3]:
        raise ValueError(f"left and right must be [B, C, H, W1] and [B, C, H, W2], got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")
    pyramid = [torch.einsum("bchx,bchu->bhxu", left, right) / math.sqrt(left.shape[1])]
    for _ in range(levels - 1):
        pyramid.append(_pool_by_two_along_width(pyramid[-1]))
    return pyramid


def feature_pyramid_1d(features: Tensor, levels: int) -> list[Tensor]:
    """The right features of :func:`corr_lookup_on_the_fly`: ``[B, C, H, W]`` and its average poolings by 2 along W
    (``levels`` tensors ``[B, C, H, W_l]``). Pooling is linear, so the correlation with level l of these is level l of
    :func:`corr_pyramid_1d`."""
    _check_tensors(features=features)
    _check_levels(levels)
    if features.dim() != 4:
        raise ValueError(f"features must be [B, C, H, W], got {tuple(features.shape)}")
    pyramid = [features]
    for _ in range(levels - 1):
        pyramid.append(_pool_by_two_along_width(pyramid[-1]))
    return pyramid


def _check_tensor_list(name, tensors):
    if not isinstance(tensors, (list, tuple)) or not all(isinstance(t, Tensor) for t in tensors):
        raise TypeError(f"{name} must be a list of Tensors, one per level, got {type(tensors).__name__}")


def _disparity_for(disparity: Tensor, like: Tensor) -> Tensor:
    """The disparity in the accumulation dtype of `like` (float32, or float64 for float64), as the kernels read it."""
    if not disparity.is_floating_point():
        raise TypeError(f"disparity must be a floating-point tensor, got {disparity.dtype}")
    return disparity.to(_accumulation_dtype(like.dtype))


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype


def corr_pyramid_lookup(pyramid: list[Tensor], disparity: Tensor, radius: int) -> Tensor:
    """The correlation-pyramid lookup of RAFT-Stereo and IGEV, all levels in one kernel.

    Pixel (b, h, x) with disparity d samples level l at ``u = (x - d) / 2**l + k`` for ``k = -radius..radius``,
    linearly between ``floor(u)`` and ``floor(u) + 1``; positions outside the row read as zero, as
    ``F.grid_sample(..., padding_mode="zeros", align_corners=True)`` does in RAFT-Stereo's ``CorrBlock1D``, and a NaN
    disparity gives NaN. RAFT-Stereo looks up ``coords1 = x - d`` and IGEV ``x - disp``, so they map as:

    - RAFT-Stereo ``corr_fn(coords1)``: ``corr_pyramid_lookup(pyramid, coords0[:, :1] - coords1[:, :1], radius)``
    - IGEV ``init_corr`` at ``disp``: ``corr_pyramid_lookup(pyramid, disp, radius)``

    Args:
        pyramid: the levels ``[B, H, W1, W2_l]``, as :func:`corr_pyramid_1d` builds them (1 to 8 levels).
        disparity: ``[B, 1, H, W1]`` in pixels, any float (read in float32, or float64 for a float64 pyramid).
        radius: r, 0 to 64.

    Returns:
        ``[B, levels * (2r + 1), H, W1]`` in the pyramid's dtype, channel ``l * (2r + 1) + k + r`` (RAFT-Stereo's
        order); float16/bfloat16 levels are interpolated in float32. The backward is a gather: each level row is read
        by its own pixel alone, so its gradient is written without atomics and is bitwise deterministic. The
        disparity gets a gradient too (RAFT-Stereo and IGEV detach it).
    """
    _check_tensor_list("pyramid", pyramid)
    _check_tensors(disparity=disparity)
    _check_not_bool(radius=radius)
    if pyramid:
        disparity = _disparity_for(disparity, pyramid[0])
    return _ops.corr_pyramid_lookup(list(pyramid), disparity, radius)


def corr_lookup_on_the_fly(left: Tensor, right_pyramid: list[Tensor], disparity: Tensor, radius: int) -> Tensor:
    """:func:`corr_pyramid_lookup` computed from the features, without the ``W1 x W2`` correlation: RAFT-Stereo's
    "alt" blocks, for memory at high resolution.

    Each sample is ``sum_c left[b, c, h, x] * right_l[b, c, h, u] / sqrt(C)`` interpolated at u as above, where
    ``right_pyramid = feature_pyramid_1d(right, levels)``: the same values as the stored pyramid's, to rounding.

    Args:
        left: ``[B, C, H, W1]``.
        right_pyramid: ``[B, C, H, W_l]`` per level, left's dtype and device.
        disparity, radius: as for :func:`corr_pyramid_lookup`.

    Returns:
        ``[B, levels * (2r + 1), H, W1]`` in left's dtype, summed in float32 for float16/bfloat16 features. The
        forward stores nothing of size ``W1 x W2``. The backward builds one level's ``[B, rows, W1, W_l]`` gradient
        at a time for a band of image rows (the stored lookup's gather) and takes the features' gradients from two
        matrix products with it; the bands are sized so that this gradient holds at most a quarter of the
        features' elements (or one row, where a row's is more), and it is as deterministic as those products are
        (cuBLAS's are, for a given GPU and setting).
    """
    _check_tensors(left=left, disparity=disparity)
    _check_tensor_list("right_pyramid", right_pyramid)
    _check_not_bool(radius=radius)
    return _ops.corr_lookup_on_the_fly(left, list(right_pyramid), _disparity_for(disparity, left), radius)


class CostVolume(nn.Module):
    """Module form of :func:`cost_volume`: ``(left, right) -> [B, 2C, max_disp, H, W]``."""

    def __init__(self, max_disp: int, *, mask_left: bool = True):
        super().__init__()
        _check_positive_int("max_disp", max_disp)
        self.max_disp = max_disp
        self.mask_left = mask_left

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        return cost_volume(left, right, self.max_disp, mask_left=self.mask_left)

    def extra_repr(self) -> str:
        return f"max_disp={self.max_disp}, mask_left={self.mask_left}"


class GwcVolume(nn.Module):
    """Module form of :func:`gwc_volume`: ``(left, right) -> [B, groups, max_disp, H, W]``."""

    def __init__(self, max_disp: int, groups: int):
        super().__init__()
        _check_positive_int("max_disp", max_disp)
        _check_positive_int("groups", groups)
        self.max_disp, self.groups = max_disp, groups

    def forward(self, left: Tensor, right: Tensor) -> Tensor:
        return gwc_volume(left, right, self.max_disp, self.groups)

    def extra_repr(self) -> str:
        return f"max_disp={self.max_disp}, groups={self.groups}"


class SoftArgmin(nn.Module):
    """Module form of :func:`soft_argmin`: ``[B, D, H, W] -> [B, H, W]``."""

    def __init__(self, *, negate: bool = True):
        super().__init__()
        self.negate = negate

    def forward(self, cost: Tensor) -> Tensor:
        return soft_argmin(cost, negate=self.negate)

    def extra_repr(self) -> str:
        return f"negate={self.negate}"


class UpsampleSoftArgmin(nn.Module):
    """Module form of :func:`upsample_soft_argmin`: ``[B, D', H', W'] -> [B, sH', sW']``."""

    def __init__(self, scale: int = 4, *, negate: bool = True):
        super().__init__()
        _check_positive_int("scale", scale)
        self.scale, self.negate = scale, negate

    def forward(self, cost: Tensor) -> Tensor:
        return upsample_soft_argmin(cost, self.scale, negate=self.negate)

    def extra_repr(self) -> str:
        return f"scale={self.scale}, negate={self.negate}"


# Fake kernels: shapes and dtypes for torch.compile, with the same argument checks as C++.

def _check_features(left: Tensor, right: Tensor, max_disp: int) -> None:
    torch._check(left.dim() == 4, lambda: f"left must be a 4-D tensor [B, C, H, W], got {left.dim()}-D")
    torch._check(left.shape == right.shape,
                 lambda: f"left and right must have the same shape, got {tuple(left.shape)} and {tuple(right.shape)}")
    torch._check(left.dtype == right.dtype,
                 lambda: f"left and right must have the same dtype, got {left.dtype} and {right.dtype}")
    torch._check(left.device == right.device,
                 lambda: f"left and right must be on the same device, got {left.device} and {right.device}")
    torch._check(left.dtype.is_floating_point, lambda: f"left must be a floating-point tensor, got {left.dtype}")
    torch._check(max_disp > 0, lambda: f"max_disp must be a positive integer, got {max_disp}")


def _check_cost(cost: Tensor) -> None:
    torch._check(cost.dim() == 4, lambda: f"cost must be a 4-D tensor [B, D, H, W], got {cost.dim()}-D")
    torch._check(cost.dtype.is_floating_point, lambda: f"cost must be a floating-point tensor, got {cost.dtype}")
    torch._check(cost.shape[1] > 0, lambda: f"cost must have at least one disparity (dim 1), got {tuple(cost.shape)}")


def _disparity_dtype(cost_dtype: torch.dtype) -> torch.dtype:
    return torch.float32 if cost_dtype in (torch.float16, torch.bfloat16) else cost_dtype


@torch.library.register_fake("msdc_ext::cost_volume")
def _cost_volume_fake(left, right, max_disp, *, mask_left=True):
    _check_features(left, right, max_disp)
    B, C, H, W = left.shape
    return left.new_empty((B, 2 * C, max_disp, H, W))


@torch.library.register_fake("msdc_ext::_cost_volume_backward")
def _cost_volume_backward_fake(grad_volume, mask_left):
    torch._check(grad_volume.dim() == 5 and grad_volume.shape[1] % 2 == 0,
                 lambda: f"grad_volume must be a 5-D tensor [B, 2C, D, H, W], got {tuple(grad_volume.shape)}")
    B, C2, _, H, W = grad_volume.shape
    return grad_volume.new_empty((B, C2 // 2, H, W)), grad_volume.new_empty((B, C2 // 2, H, W))


@torch.library.register_fake("msdc_ext::gwc_volume")
def _gwc_volume_fake(left, right, max_disp, groups):
    _check_features(left, right, max_disp)
    torch._check(groups > 0, lambda: f"groups must be a positive integer, got {groups}")
    torch._check(left.shape[1] % groups == 0,
                 lambda: f"groups must divide the channels: {left.shape[1]} channels, {groups} groups")
    B, _, H, W = left.shape
    return left.new_empty((B, groups, max_disp, H, W))


@torch.library.register_fake("msdc_ext::_gwc_volume_backward")
def _gwc_volume_backward_fake(grad_volume, left, right):
    torch._check(grad_volume.dim() == 5, lambda: f"grad_volume must be [B, G, D, H, W], got {tuple(grad_volume.shape)}")
    return left.new_empty(left.shape), right.new_empty(right.shape)


@torch.library.register_fake("msdc_ext::soft_argmin")
def _soft_argmin_fake(cost, *, negate=True):
    _check_cost(cost)
    B, _, H, W = cost.shape
    dtype = _disparity_dtype(cost.dtype)
    return cost.new_empty((B, H, W), dtype=dtype), cost.new_empty((B, H, W), dtype=dtype)


@torch.library.register_fake("msdc_ext::upsample_soft_argmin")
def _upsample_soft_argmin_fake(cost, scale=4, *, negate=True):
    _check_cost(cost)
    torch._check(scale >= 1, lambda: f"scale must be a positive integer, got {scale}")
    B, _, H, W = cost.shape
    dtype = _disparity_dtype(cost.dtype)
    shape = (B, scale * H, scale * W)
    return cost.new_empty(shape, dtype=dtype), cost.new_empty(shape, dtype=dtype)


@torch.library.register_fake("msdc_ext::_upsample_soft_argmin_backward")
def _upsample_soft_argmin_backward_fake(grad_disparity, cost, disparity, logsumexp, scale, negate):
    torch._check(cost.dim() == 4, lambda: f"cost must be a 4-D tensor [B, D, H, W], got {cost.dim()}-D")
    return cost.new_empty(cost.shape)


def _check_concat_volume_conv3d(left, right, weight, max_disp, stride):
    _check_features(left, right, max_disp)
    torch._check(weight.dim() == 5 and weight.shape[1] == 2 * left.shape[1] and tuple(weight.shape[2:]) == (3, 3, 3),
                 lambda: f"weight must be [F, 2C, 3, 3, 3] with 2C = {2 * left.shape[1]}, got {tuple(weight.shape)}")
    torch._check(weight.dtype == left.dtype, lambda: f"weight must have the features' dtype {left.dtype}")
    torch._check(stride > 0, lambda: f"stride must be a positive integer, got {stride}")
    B, _, H, W = left.shape
    return [B, weight.shape[0], *((n - 1) // stride + 1 for n in (max_disp, H, W))]


@torch.library.register_fake("msdc_ext::concat_volume_conv3d")
def _concat_volume_conv3d_fake(left, right, weight, max_disp, *, stride=1, mask_left=True):
    return left.new_empty(_check_concat_volume_conv3d(left, right, weight, max_disp, stride))


@torch.library.register_fake("msdc_ext::_concat_volume_conv3d_backward")
def _concat_volume_conv3d_backward_fake(grad, left, right, weight, max_disp, stride, mask_left):
    torch._check(list(grad.shape) == _check_concat_volume_conv3d(left, right, weight, max_disp, stride),
                 lambda: f"grad must have the output's shape, got {tuple(grad.shape)}")
    return left.new_empty(left.shape), right.new_empty(right.shape), weight.new_empty(weight.shape)


@torch.library.register_fake("msdc_ext::_soft_argmin_backward")
def _soft_argmin_backward_fake(grad_disparity, cost, disparity, logsumexp, negate):
    torch._check(cost.dim() == 4, lambda: f"cost must be a 4-D tensor [B, D, H, W], got {cost.dim()}-D")
    return cost.new_empty(cost.shape)


def _check_lookup(levels, disparity, radius, batch, height, width, name):
    torch._check(1 <= len(levels) <= 8, lambda: f"{name} must have 1 to 8 levels, got {len(levels)}")
    torch._check(0 <= radius <= 64, lambda: f"radius must be an integer in [0, 64], got {radius}")
    torch._check(tuple(disparity.shape) == (batch, 1, height, width),
                 lambda: f"disparity must be [B, 1, H, W1] = [{batch}, 1, {height}, {width}], got "
                         f"{tuple(disparity.shape)}")
    return (batch, len(levels) * (2 * radius + 1), height, width)


@torch.library.register_fake("msdc_ext::corr_pyramid_lookup")
def _corr_pyramid_lookup_fake(pyramid, disparity, radius):
    torch._check(len(pyramid) > 0, lambda: "pyramid must have 1 to 8 levels, got 0")
    B, H, W1, _ = pyramid[0].shape
    for level in pyramid:
        torch._check(level.dim() == 4 and tuple(level.shape[:3]) == (B, H, W1) and level.dtype == pyramid[0].dtype,
                     lambda level=level: f"pyramid's levels must be [{B}, {H}, {W1}, W_l] of one dtype, got "
                                         f"{tuple(level.shape)}")
    return pyramid[0].new_empty(_check_lookup(pyramid, disparity, radius, B, H, W1, "pyramid"))


@torch.library.register_fake("msdc_ext::_corr_pyramid_lookup_backward")
def _corr_pyramid_lookup_backward_fake(grad, disparity, widths, radius):
    B, _, H, W1 = disparity.shape
    return [grad.new_empty((B, H, W1, width)) for width in widths]


@torch.library.register_fake("msdc_ext::_corr_pyramid_lookup_disparity_backward")
def _corr_pyramid_lookup_disparity_backward_fake(grad, pyramid, disparity, radius):
    return disparity.new_empty(disparity.shape)


@torch.library.register_fake("msdc_ext::corr_lookup_on_the_fly")
def _corr_lookup_on_the_fly_fake(left, right_pyramid, disparity, radius):
    torch._check(left.dim() == 4, lambda: f"left must be a 4-D tensor [B, C, H, W1], got {left.dim()}-D")
    B, C, H, W1 = left.shape
    torch._check(len(right_pyramid) > 0, lambda: "right_pyramid must have 1 to 8 levels, got 0")
    for level in right_pyramid:
        torch._check(level.dim() == 4 and tuple(level.shape[:3]) == (B, C, H) and level.dtype == left.dtype,
                     lambda level=level: f"right_pyramid's levels must be [{B}, {C}, {H}, W_l] of left's dtype, "
                                         f"got {tuple(level.shape)}")
    return left.new_empty(_check_lookup(right_pyramid, disparity, radius, B, H, W1, "right_pyramid"))


@torch.library.register_fake("msdc_ext::_corr_lookup_on_the_fly_disparity_backward")
def _corr_lookup_on_the_fly_disparity_backward_fake(grad, left, right_pyramid, disparity, radius):
    return disparity.new_empty(disparity.shape)


# Autograd. Each backward calls its own op, so it is itself traceable by torch.compile.

def _cost_volume_setup_context(ctx, inputs, keyword_only_inputs, output):
    ctx.mask_left = keyword_only_inputs.get("mask_left", True)


def _cost_volume_backward(ctx, grad_volume):
    need_left, need_right = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    if not (need_left or need_right):
        return None, None, None
    grad_left, grad_right = _ops._cost_volume_backward(grad_volume, ctx.mask_left)
    return grad_left if need_left else None, grad_right if need_right else None, None


torch.library.register_autograd(
    "msdc_ext::cost_volume", _cost_volume_backward, setup_context=_cost_volume_setup_context)


# The volume is linear in its inputs and its backward is the adjoint, so the backward of the
# backward is the forward again: double backward (gradgradcheck, gradient penalties) for free.
def _cost_volume_adjoint_setup_context(ctx, inputs, output):
    ctx.max_disp = inputs[0].shape[2]
    ctx.mask_left = inputs[1]


def _cost_volume_adjoint_backward(ctx, grad_grad_left, grad_grad_right):
    if not ctx.needs_input_grad[0]:
        return None, None
    return _ops.cost_volume(grad_grad_left, grad_grad_right, ctx.max_disp, mask_left=ctx.mask_left), None


torch.library.register_autograd(
    "msdc_ext::_cost_volume_backward", _cost_volume_adjoint_backward,
    setup_context=_cost_volume_adjoint_setup_context)


def _gwc_volume_setup_context(ctx, inputs, output):
    ctx.save_for_backward(inputs[0], inputs[1])


def _gwc_volume_backward(ctx, grad_volume):
    need_left, need_right = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    if not (need_left or need_right):
        return None, None, None, None
    left, right = ctx.saved_tensors
    grad_left, grad_right = _ops._gwc_volume_backward(grad_volume, left, right)
    return grad_left if need_left else None, grad_right if need_right else None, None, None


torch.library.register_autograd(
    "msdc_ext::gwc_volume", _gwc_volume_backward, setup_context=_gwc_volume_setup_context)


def _soft_argmin_setup_context(ctx, inputs, keyword_only_inputs, output):
    disparity, logsumexp = output
    ctx.mark_non_differentiable(logsumexp)
    ctx.negate = keyword_only_inputs.get("negate", True)
    ctx.save_for_backward(inputs[0], disparity, logsumexp)


def _soft_argmin_backward(ctx, grad_disparity, _grad_logsumexp):
    if not ctx.needs_input_grad[0]:
        return None
    cost, disparity, logsumexp = ctx.saved_tensors
    return _ops._soft_argmin_backward(grad_disparity, cost, disparity, logsumexp, ctx.negate)


torch.library.register_autograd(
    "msdc_ext::soft_argmin", _soft_argmin_backward, setup_context=_soft_argmin_setup_context)


def _upsample_soft_argmin_setup_context(ctx, inputs, keyword_only_inputs, output):
    disparity, logsumexp = output
    ctx.mark_non_differentiable(logsumexp)
    ctx.scale = inputs[1] if len(inputs) > 1 else 4
    ctx.negate = keyword_only_inputs.get("negate", True)
    ctx.save_for_backward(inputs[0], disparity, logsumexp)


def _upsample_soft_argmin_backward(ctx, grad_disparity, _grad_logsumexp):
    if not ctx.needs_input_grad[0]:
        return None, None
    cost, disparity, logsumexp = ctx.saved_tensors
    return _ops._upsample_soft_argmin_backward(
        grad_disparity, cost, disparity, logsumexp, ctx.scale, ctx.negate), None


torch.library.register_autograd(
    "msdc_ext::upsample_soft_argmin", _upsample_soft_argmin_backward,
    setup_context=_upsample_soft_argmin_setup_context)


def _concat_volume_conv3d_setup_context(ctx, inputs, keyword_only_inputs, output):
    left, right, weight, ctx.max_disp = inputs
    ctx.stride = keyword_only_inputs.get("stride", 1)
    ctx.mask_left = keyword_only_inputs.get("mask_left", True)
    ctx.save_for_backward(left, right, weight)


def _concat_volume_conv3d_backward(ctx, grad):
    if not any(ctx.needs_input_grad[:3]):
        return None, None, None, None
    left, right, weight = ctx.saved_tensors
    grads = _ops._concat_volume_conv3d_backward(grad, left, right, weight, ctx.max_disp, ctx.stride, ctx.mask_left)
    return (*(g if need else None for g, need in zip(grads, ctx.needs_input_grad[:3])), None)


torch.library.register_autograd(
    "msdc_ext::concat_volume_conv3d", _concat_volume_conv3d_backward,
    setup_context=_concat_volume_conv3d_setup_context)


def _corr_pyramid_lookup_setup_context(ctx, inputs, output):
    pyramid, disparity, ctx.radius = inputs
    ctx.widths = [level.shape[-1] for level in pyramid]
    ctx.save_for_backward(disparity, *pyramid)


def _corr_pyramid_lookup_backward(ctx, grad):
    need_levels, need_disparity = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    disparity, *pyramid = ctx.saved_tensors
    grad_pyramid = [None] * len(pyramid)
    if any(need_levels):  # a level that needs no gradient gets width 0: nothing is computed for it
        widths = [width if need else 0 for width, need in zip(ctx.widths, need_levels)]
        grads = _ops._corr_pyramid_lookup_backward(grad, disparity, widths, ctx.radius)
        grad_pyramid = [g if need else None for g, need in zip(grads, need_levels)]
    grad_disparity = _ops._corr_pyramid_lookup_disparity_backward(grad, pyramid, disparity, ctx.radius) \
        if need_disparity else None
    return grad_pyramid, grad_disparity, None


torch.library.register_autograd(
    "msdc_ext::corr_pyramid_lookup", _corr_pyramid_lookup_backward, setup_context=_corr_pyramid_lookup_setup_context)


def _corr_lookup_on_the_fly_setup_context(ctx, inputs, output):
    left, right_pyramid, disparity, ctx.radius = inputs
    ctx.save_for_backward(left, disparity, *right_pyramid)


def _corr_lookup_on_the_fly_backward(ctx, grad):
    need_left, need_levels, need_disparity = ctx.needs_input_grad[:3]
    left, disparity, *right_pyramid = ctx.saved_tensors
    B, C, H, W1 = left.shape
    scale = 1 / math.sqrt(C)
    grad_left = torch.zeros_like(left) if need_left else None
    grad_levels = [torch.zeros_like(right) if need else None for right, need in zip(right_pyramid, need_levels)]
    # bands of rows whose widest level gradient [B, rows, W1, W_l] holds at most a quarter of left's elements
    # (or one row)
    widest = max(right.shape[-1] for right in right_pyramid)
    rows = max(1, min(H, (B * C * H * W1 // 4) // max(1, B * W1 * widest)))
    for top in range(0, H, rows):
        band = slice(top, min(H, top + rows))
        band_grad, band_disparity, band_left = grad[:, :, band], disparity[:, :, band], left[:, :, band]
        for l, right in enumerate(right_pyramid):
            if not (need_left or need_levels[l]):
                continue
            widths = [right.shape[-1] if i == l else 0 for i in range(len(right_pyramid))]
            level_grad = _ops._corr_pyramid_lookup_backward(band_grad, band_disparity, widths, ctx.radius)[l]
            if need_left:
                grad_left[:, :, band] += torch.einsum("bhxu,bchu->bchx", level_grad, right[:, :, band]) * scale
            if need_levels[l]:
                grad_levels[l][:, :, band] += torch.einsum("bhxu,bchx->bchu", level_grad, band_left) * scale
    grad_disparity = _ops._corr_lookup_on_the_fly_disparity_backward(
        grad, left, right_pyramid, disparity, ctx.radius) if need_disparity else None
    return grad_left, grad_levels, grad_disparity, None


torch.library.register_autograd(
    "msdc_ext::corr_lookup_on_the_fly", _corr_lookup_on_the_fly_backward,
    setup_context=_corr_lookup_on_the_fly_setup_context)


# Autocast. These ops are bandwidth-bound and accumulate in float32 whatever their input dtype, so
# under torch.autocast they take their inputs as they come: bf16/fp16 features stay bf16/fp16.
# Only inputs of mixed floating dtypes (say a bf16 conv output next to an fp32 tensor) are promoted
# to a common dtype, where the plain kernels would reject them. torch.library.register_autocast
# casts to one fixed dtype and does not accept keyword arguments, so this is registered directly.
_autocast_library = torch.library.Library("msdc_ext", "IMPL")


def _register_autocast_passthrough(name):
    op = getattr(_ops, name).default

    def make_kernel(autocast_key):
        def kernel(_keyset, *args, **kwargs):
            floating = [a.dtype for a in args if isinstance(a, Tensor) and a.is_floating_point()]
            common = functools.reduce(torch.promote_types, floating) if floating else None
            args = tuple(a.to(common) if isinstance(a, Tensor) and a.is_floating_point() else a for a in args)
            with torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(autocast_key)):
                return op(*args, **kwargs)

        return kernel

    for key_name in ("AutocastCPU", "AutocastCUDA"):
        _autocast_library.impl(name, make_kernel(getattr(torch._C.DispatchKey, key_name)), key_name,
                               with_keyset=True)


for _name in ("cost_volume", "gwc_volume", "soft_argmin", "upsample_soft_argmin"):
    _register_autocast_passthrough(_name)


# concat_volume_conv3d is a convolution: under autocast it runs in the autocast dtype, as conv3d does,
# and sums in float32 whatever that dtype.
def _register_autocast_lower_precision(name):
    op = getattr(_ops, name).default

    def make_kernel(autocast_key, device_type):
        def kernel(_keyset, *args, **kwargs):
            dtype = torch.get_autocast_dtype(device_type)
            args = tuple(a.to(dtype) if isinstance(a, Tensor) and a.is_floating_point() else a for a in args)
            with torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(autocast_key)):
                return op(*args, **kwargs)

        return kernel

    for key_name, device_type in (("AutocastCPU", "cpu"), ("AutocastCUDA", "cuda")):
        _autocast_library.impl(name, make_kernel(getattr(torch._C.DispatchKey, key_name), device_type), key_name,
                               with_keyset=True)


_register_autocast_lower_precision("concat_volume_conv3d")


# The lookups take their correlations or features as they come, as the volumes do; mixed dtypes among them are
# promoted to a common one, and the disparity follows in that dtype's accumulation type.
def _register_autocast_lookup(name, disparity_index):
    op = getattr(_ops, name).default

    def make_kernel(autocast_key):
        def kernel(_keyset, *args):
            features = [t for i, a in enumerate(args) if i != disparity_index
                        for t in (a if isinstance(a, (list, tuple)) else [a]) if isinstance(t, Tensor)]
            if not features:  # an empty pyramid: the op says what it expects
                with torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(autocast_key)):
                    return op(*args)
            common = functools.reduce(torch.promote_types, [t.dtype for t in features])

            def cast(i, a):
                if i == disparity_index:
                    return a.to(_accumulation_dtype(common))
                if isinstance(a, (list, tuple)):
                    return [t.to(common) for t in a]
                return a.to(common) if isinstance(a, Tensor) else a

            with torch._C._ExcludeDispatchKeyGuard(torch._C.DispatchKeySet(autocast_key)):
                return op(*(cast(i, a) for i, a in enumerate(args)))

        return kernel

    for key_name in ("AutocastCPU", "AutocastCUDA"):
        _autocast_library.impl(name, make_kernel(getattr(torch._C.DispatchKey, key_name)), key_name,
                               with_keyset=True)


_register_autocast_lookup("corr_pyramid_lookup", 1)
_register_autocast_lookup("corr_lookup_on_the_fly", 2)
