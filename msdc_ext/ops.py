"""Public stereo ops: typed wrappers with shapes in their docstrings, and nn.Module forms.

The schemas and the CPU/CUDA kernels live in csrc/; fake_kernels.py, autograd_formulas.py and
autocast_policies.py register the ops' fake kernels, derivatives and autocast behaviour.
"""
import math

import torch
from torch import Tensor, nn

__all__ = ["cost_volume", "gwc_volume", "correlation_volume", "soft_argmin", "upsample_soft_argmin",
           "concat_volume_conv3d", "corr_pyramid_1d", "feature_pyramid_1d", "corr_pyramid_lookup",
           "corr_lookup_on_the_fly", "volume_pyramid_1d", "volume_pyramid_lookup", "CombinedGeoEncodingLookup",
           "CostVolume", "GwcVolume", "SoftArgmin", "UpsampleSoftArgmin"]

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


def _check_int_in(name, value, low, high):
    if isinstance(value, bool) or not isinstance(value, int):
        raise TypeError(f"{name} must be an int, got {value!r}")
    if not low <= value <= high:
        raise ValueError(f"{name} must be an int from {low} to {high}, got {value}")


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
    (a factor D fewer operations than the conv3d), as batched matrix products of the weight and the
    view's rows, and gathers their 18 shifted planes into each output element. The backward gathers
    too (no float atomics), then takes the gradients of the views and the weight through the
    products' transposes (cuBLAS on CUDA, bitwise repeatable on one card and stream; under
    ``torch.use_deterministic_algorithms(True)`` it needs ``CUBLAS_WORKSPACE_CONFIG``, as torch's own
    matrix products do). On CUDA the products of float16/bfloat16 inputs take them in that type and
    accumulate in float32 (the backward rounds its gathered tap gradients to that type first), and
    those of float32 inputs follow ``torch.backends.cuda.matmul.allow_tf32`` (off by default), where
    conv3d follows cuDNN's flag.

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


def _pool_by_two(tensor: Tensor, dim: int) -> Tensor:
    """Average pooling by 2 along `dim` (an odd last entry is dropped), as RAFT-Stereo's and IGEV's
    avg_pool2d([1, 2]) pool; a size of one pools to none. Written as a reshape, so that an exported graph pools
    any size alike."""
    dim = dim % tensor.dim()
    pairs = tensor.shape[dim] // 2
    return tensor.narrow(dim, 0, 2 * pairs).unflatten(dim, (pairs, 2)).mean(dim + 1)


def _pooled_pyramid(tensor: Tensor, levels: int, dim: int) -> list[Tensor]:
    """tensor, then levels - 1 poolings by 2 along dim, each of the one before."""
    pyramid = [tensor]
    for _ in range(levels - 1):
        pyramid.append(_pool_by_two(pyramid[-1], dim))
    return pyramid


def _check_levels(levels: int) -> None:
    if isinstance(levels, bool) or not isinstance(levels, int) or levels < 1:
        raise ValueError(f"levels must be a positive int, got {levels!r}")


# The lookups' limits (kMaxLookupLevels and kMaxLookupRadius of csrc/corr_lookup.h)
MAX_LOOKUP_LEVELS = 8
MAX_LOOKUP_RADIUS = 64


def corr_pyramid_1d(left: Tensor, right: Tensor, levels: int, *, scaled: bool = True) -> list[Tensor]:
    """The 1-D all-pairs correlation pyramid of RAFT-Stereo's ``CorrBlock1D`` and IGEV's ``init_corr``, for
    :func:`corr_pyramid_lookup`.

    Args:
        left, right: features ``[B, C, H, W1]`` and ``[B, C, H, W2]``.
        levels: the number of levels L.
        scaled: divide by ``sqrt(C)``, as RAFT-Stereo does; IGEV's correlation is not divided (``scaled=False``).

    Returns:
        ``levels`` tensors ``[B, H, W1, W2_l]``: level 0 is ``sum_c left[b, c, h, x] * right[b, c, h, u] / sqrt(C)``
        (a batched matrix product; without the division when not ``scaled``), level l the average pooling by 2
        along the last dimension of level l - 1 (``W2_l = W2_(l-1) // 2``). RAFT-Stereo divides by a float32
        ``sqrt(C)``; in float64 that differs from this exact one by about 2e-8 relative.
    """
    _check_tensors(left=left, right=right)
    _check_levels(levels)
    if left.dim() != 4 or right.dim() != 4 or left.shape[:3] != right.shape[:3]:
        raise ValueError(f"left and right must be [B, C, H, W1] and [B, C, H, W2], got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")
    correlation = torch.einsum("bchx,bchu->bhxu", left, right)
    return _pooled_pyramid(correlation / math.sqrt(left.shape[1]) if scaled else correlation, levels, -1)


def feature_pyramid_1d(features: Tensor, levels: int) -> list[Tensor]:
    """The right features of :func:`corr_lookup_on_the_fly`: ``[B, C, H, W]`` and its average poolings by 2 along W
    (``levels`` tensors ``[B, C, H, W_l]``). Pooling is linear, so the correlation with level l of these is level l of
    :func:`corr_pyramid_1d`."""
    _check_tensors(features=features)
    _check_levels(levels)
    if features.dim() != 4:
        raise ValueError(f"features must be [B, C, H, W], got {tuple(features.shape)}")
    return _pooled_pyramid(features, levels, -1)


def _check_tensor_list(name, tensors):
    if not isinstance(tensors, (list, tuple)) or not all(isinstance(t, Tensor) for t in tensors):
        raise TypeError(f"{name} must be a list of Tensors, one per level, got {type(tensors).__name__}")


def _disparity_for(disparity: Tensor, like: Tensor, name: str = "disparity") -> Tensor:
    """The disparity in the accumulation dtype of `like` (float32, or float64 for float64), as the kernels read it."""
    if not disparity.is_floating_point():
        raise TypeError(f"{name} must be a floating-point tensor, got {disparity.dtype}")
    return disparity.to(_accumulation_dtype(like.dtype))


def _accumulation_dtype(dtype: torch.dtype) -> torch.dtype:
    """float32 for float16/bfloat16, the dtype itself otherwise: what the kernels accumulate in."""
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


def volume_pyramid_1d(volume: Tensor, levels: int) -> list[Tensor]:
    """The geometry pyramid of IGEV's ``Combined_Geo_Encoding_Volume``, for :func:`volume_pyramid_lookup`.

    Args:
        volume: the geometry encoding volume ``[B, C, D, H, W]``.
        levels: the number of levels L.

    Returns:
        ``levels`` tensors ``[B, C, D_l, H, W]``: level 0 is ``volume``, level l the average pooling by 2 along D of
        level l - 1 (``D_l = D_(l-1) // 2``, IGEV's ``avg_pool2d([1, 2])`` of its ``[B*H*W, C, 1, D]`` view). The
        layout stays IGEV's volume's, so that no copy is made; the kernels read each (b, c, h, w)'s D_l taps at a
        stride of H * W.
    """
    _check_tensors(volume=volume)
    _check_levels(levels)
    if volume.dim() != 5:
        raise ValueError(f"volume must be [B, C, D, H, W], got {tuple(volume.shape)}")
    return _pooled_pyramid(volume, levels, 2)


def volume_pyramid_lookup(pyramid: list[Tensor], disparity: Tensor, radius: int, *,
                          corr_pyramid: list[Tensor] | None = None, corr_disparity: Tensor | None = None) -> Tensor:
    """IGEV's geometry lookup, all levels (and, with ``corr_pyramid``, its correlation lookup) in one kernel.

    Pixel (b, h, x) with disparity d samples every channel of level l at ``u = d / 2**l + k`` for
    ``k = -radius..radius``, linearly between ``floor(u)`` and ``floor(u) + 1``; positions outside ``[0, D_l)`` read
    as zero, as ``F.grid_sample(..., padding_mode="zeros", align_corners=True)`` does in IGEV, and a NaN disparity
    gives NaN.

    Args:
        pyramid: the levels ``[B, C, D_l, H, W]``, as :func:`volume_pyramid_1d` builds them (1 to 8 levels).
        disparity: ``[B, 1, H, W]`` in pixels, any float (read in float32, or float64 for a float64 pyramid).
        radius: r, 0 to 64.
        corr_pyramid: optional correlation levels ``[B, H, W, W_l]`` (one per geometry level, the geometry's dtype),
            as ``corr_pyramid_1d(..., scaled=False)`` builds IGEV's; each is sampled as :func:`corr_pyramid_lookup`
            samples it, at ``(x - corr_disparity) / 2**l + k``.
        corr_disparity: ``[B, 1, H, W]``, given exactly when ``corr_pyramid`` is.

    Returns:
        ``[B, levels * C * (2r + 1), H, W]`` in the pyramid's dtype, channel ``(l * C + c) * (2r + 1) + k + r``.
        With ``corr_pyramid``, ``[B, levels * (C + 1) * (2r + 1), H, W]``: each level's C * (2r + 1) geometry
        channels, then its 2r + 1 correlation channels, IGEV's order. float16/bfloat16 levels are interpolated in
        float32. The backward is a gather (each level element is read by its own pixel alone), so the levels'
        gradients are written without atomics and are bitwise deterministic; both disparities get gradients too.
    """
    _check_tensor_list("pyramid", pyramid)
    _check_tensors(disparity=disparity)
    _check_not_bool(radius=radius)
    if corr_pyramid is None:
        corr_pyramid = []
    _check_tensor_list("corr_pyramid", corr_pyramid)
    if corr_disparity is not None:
        _check_tensors(corr_disparity=corr_disparity)
    if pyramid:
        disparity = _disparity_for(disparity, pyramid[0])
        if corr_disparity is not None:
            corr_disparity = _disparity_for(corr_disparity, pyramid[0], "corr_disparity")
    return _ops.volume_pyramid_lookup(list(pyramid), disparity, radius, list(corr_pyramid), corr_disparity)


class CombinedGeoEncodingLookup:
    """IGEV-Stereo's ``Combined_Geo_Encoding_Volume`` on the fused lookup: the same constructor, call, output shape,
    channel order and values, so that porting IGEV-Stereo is a one-line change:

        geo_block = msdc_ext.CombinedGeoEncodingLookup(match_left.float(), match_right.float(),
                                                       geo_encoding_volume.float(), radius=r, num_levels=L)

    Built once from the features ``[B, C_f, H, W]`` (IGEV's ``init_fmap1``, ``init_fmap2``) and the geometry encoding
    volume ``[B, C, D, H, W]``: the unscaled correlation pyramid (:func:`corr_pyramid_1d` with ``scaled=False``) and
    the geometry pyramid (:func:`volume_pyramid_1d`). Each call ``lookup(disp, coords)``, ``disp [B, 1, H, W]`` and
    the pixel columns ``coords [B, H, W, 1]``, is one :func:`volume_pyramid_lookup`: the geometry at
    ``disp / 2**l + k`` and the correlation at ``(coords - disp) / 2**l + k``, as float32
    ``[B, L * (C + 1) * (2r + 1), H, W]``. It makes no host sync (IGEV's sampler checks its grid with
    ``torch.unique`` on every call) and traces whole under ``torch.compile(fullgraph=True)``. Gradients reach the
    volume, both feature maps, ``disp`` and ``coords``.
    """

    def __init__(self, init_fmap1: Tensor, init_fmap2: Tensor, geo_volume: Tensor, num_levels: int = 2,
                 radius: int = 4):
        _check_tensors(init_fmap1=init_fmap1, init_fmap2=init_fmap2, geo_volume=geo_volume)
        # checked here, under the names given, rather than inside the pyramids and the first call
        _check_int_in("num_levels", num_levels, 1, MAX_LOOKUP_LEVELS)
        _check_int_in("radius", radius, 0, MAX_LOOKUP_RADIUS)
        if init_fmap1.dim() != 4 or init_fmap2.dim() != 4 or init_fmap1.shape[:3] != init_fmap2.shape[:3]:
            raise ValueError(f"init_fmap1 and init_fmap2 must be [B, C_f, H, W] and [B, C_f, H, W2], got "
                             f"{tuple(init_fmap1.shape)} and {tuple(init_fmap2.shape)}")
        if geo_volume.dim() != 5 or (geo_volume.shape[0], *geo_volume.shape[3:]) != (
                init_fmap1.shape[0], *init_fmap1.shape[2:]):
            raise ValueError(f"geo_volume must be [B, C, D, H, W] with init_fmap1's B, H and W, got "
                             f"{tuple(geo_volume.shape)} for init_fmap1 {tuple(init_fmap1.shape)}")
        if not init_fmap1.device == init_fmap2.device == geo_volume.device:
            raise ValueError(f"init_fmap1, init_fmap2 and geo_volume must be on one device, got {init_fmap1.device}, "
                             f"{init_fmap2.device} and {geo_volume.device}")
        self.num_levels, self.radius = num_levels, radius
        self.geo_volume_pyramid = volume_pyramid_1d(geo_volume, num_levels)
        corr_pyramid = corr_pyramid_1d(init_fmap1, init_fmap2, num_levels, scaled=False)
        self.init_corr_pyramid = [level.to(geo_volume.dtype) for level in corr_pyramid]

    def __call__(self, disp: Tensor, coords: Tensor) -> Tensor:
        _check_tensors(disp=disp, coords=coords)
        level = self.geo_volume_pyramid[0]
        B, H, W = level.shape[0], *level.shape[3:]
        if tuple(disp.shape) != (B, 1, H, W) or tuple(coords.shape) != (B, H, W, 1):
            raise ValueError(f"disp must be [B, 1, H, W] and coords [B, H, W, 1] with geo_volume's B = {B}, H = {H} "
                             f"and W = {W}, got {tuple(disp.shape)} and {tuple(coords.shape)}")
        # the correlation's column coords - disp, as the disparity x - corr_disparity that the kernel reads
        columns = torch.arange(disp.shape[-1], dtype=disp.dtype, device=disp.device)
        corr_disparity = disp + (columns - coords.to(disp.dtype).permute(0, 3, 1, 2))
        return volume_pyramid_lookup(self.geo_volume_pyramid, disp, self.radius, corr_pyramid=self.init_corr_pyramid,
                                     corr_disparity=corr_disparity).float()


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


# The fake kernels, autograd formulas and autocast policies register with torch.library on import.
from . import autocast_policies, autograd_formulas, fake_kernels  # noqa: E402, F401
