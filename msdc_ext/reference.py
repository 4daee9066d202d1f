"""Pure-PyTorch versions of every msdc_ext op: the truth for the tests and the baseline for
the benchmarks. They are written the way stereo repos write them, not for speed."""
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cost_volume_loop", "cost_volume", "gwc_volume_loop", "correlation_volume_loop", "soft_argmin",
           "upsample_soft_argmin", "concat_volume_conv3d", "corr_pyramid_lookup", "corr_lookup_on_the_fly",
           "volume_pyramid_lookup", "CombinedGeoEncodingVolume", "grid_sample_rows", "gather_rows"]


def cost_volume_loop(left: Tensor, right: Tensor, max_disp: int, *, mask_left: bool = True) -> Tensor:
    """The PSMNet/GC-Net loop: one slice assignment per disparity into a zeroed volume."""
    B, C, H, W = left.shape
    volume = left.new_zeros(B, 2 * C, max_disp, H, W)
    for d in range(max_disp):
        if mask_left:
            volume[:, :C, d, :, d:] = left[:, :, :, d:]
        else:
            volume[:, :C, d] = left
        if d < W:
            volume[:, C:, d, :, d:] = right[:, :, :, : W - d]
    return volume


def cost_volume(left: Tensor, right: Tensor, max_disp: int, *, mask_left: bool = True) -> Tensor:
    """Vectorized volume: one gather of the right features at w - d, no Python loop."""
    B, C, H, W = left.shape
    disparities = torch.arange(max_disp, device=left.device)
    source_w = torch.arange(W, device=left.device)[None, :] - disparities[:, None]  # [D, W]
    valid = (source_w >= 0)[:, None, :]  # [D, 1, W], broadcasts over H
    shifted = right[..., source_w.clamp(min=0)].permute(0, 1, 3, 2, 4)  # [B, C, D, H, W]
    zero = left.new_zeros(())
    left_volume = left[:, :, None].expand(B, C, max_disp, H, W)
    if mask_left:
        left_volume = torch.where(valid, left_volume, zero)
    return torch.cat([left_volume, torch.where(valid, shifted, zero)], dim=1)


def gwc_volume_loop(left: Tensor, right: Tensor, max_disp: int, groups: int) -> Tensor:
    """The GwcNet loop: per disparity, the group-wise mean of left * shifted right."""
    B, C, H, W = left.shape
    volume = left.new_zeros(B, groups, max_disp, H, W)
    for d in range(min(max_disp, W)):
        product = left[:, :, :, d:] * right[:, :, :, : W - d]
        volume[:, :, d, :, d:] = product.view(B, groups, C // groups, H, W - d).mean(dim=2)
    return volume


def correlation_volume_loop(left: Tensor, right: Tensor, max_disp: int) -> Tensor:
    """Correlation (mean over channels) per disparity: the one-group case, [B, D, H, W]."""
    return gwc_volume_loop(left, right, max_disp, 1)[:, 0]


def soft_argmin(cost: Tensor, *, negate: bool = True) -> Tensor:
    """softmax over disparities, then the expectation of d (the GC-Net/PSMNet head)."""
    probability = torch.softmax(-cost if negate else cost, dim=1)
    disparities = torch.arange(cost.shape[1], dtype=probability.dtype, device=cost.device)
    return (probability * disparities.view(1, -1, 1, 1)).sum(dim=1)


def upsample_soft_argmin(cost: Tensor, scale: int = 4, *, negate: bool = True) -> Tensor:
    """The PSMNet/GwcNet head: trilinear upsampling of the whole volume, then soft-argmin."""
    B, D, H, W = cost.shape
    volume = F.interpolate(cost[:, None], size=(scale * D, scale * H, scale * W), mode="trilinear",
                           align_corners=False)[:, 0]
    return soft_argmin(volume, negate=negate)


def concat_volume_conv3d(left: Tensor, right: Tensor, weight: Tensor, max_disp: int, *, stride: int = 1,
                         mask_left: bool = True) -> Tensor:
    """The volume, then the conv: what a PSMNet-style network's first 3D layer does."""
    return F.conv3d(cost_volume(left, right, max_disp, mask_left=mask_left), weight, stride=stride, padding=1)


def grid_sample_rows(rows: Tensor, positions: Tensor) -> Tensor:
    """grid_sample(align_corners=True, zero padding) of the signals rows [N, C, width] at positions [N, S] (in
    taps): [N, C, S], as RAFT-Stereo and IGEV sample. One zero tap more lets a width of 1 be normalized, and zero
    padding reads the same; a width of 0 (a level pooled away) reads zero."""
    N, C, width = rows.shape
    if width == 0:  # zero, or NaN at a NaN position, as the kernels read
        zeros = rows.new_zeros(N, C, positions.shape[-1])
        return torch.where(positions.isnan()[:, None, :], torch.full_like(zeros, float("nan")), zeros)
    padded = F.pad(rows, (0, 1)).unsqueeze(2)  # [N, C, 1, width + 1]
    x = 2 * positions / width - 1
    grid = torch.stack([x, torch.zeros_like(x)], dim=-1).unsqueeze(1).to(rows.dtype)  # [N, 1, S, 2]
    return F.grid_sample(padded, grid, mode="bilinear", padding_mode="zeros", align_corners=True)[:, :, 0]


def gather_rows(rows: Tensor, positions: Tensor) -> Tensor:
    """The same samples as grid_sample_rows from two gathers and a blend: differentiable to any order, where
    grid_sample's backward has no derivative on CUDA. Taps outside the signal read zero, and a NaN position NaN."""
    N, C, width = rows.shape
    base = positions.floor()
    frac = (positions - base).to(rows.dtype)
    padded = F.pad(rows, (0, 1))  # tap `width` is the zero that every outside tap reads
    low, high = (base.nan_to_num(nan=-2.0).clamp(-2, width) + offset for offset in (0, 1))  # both outside past the ends
    taps = []
    for tap in (low, high):
        inside = (tap >= 0) & (tap < width)
        index = torch.where(inside, tap, torch.full_like(tap, width)).long()
        taps.append(padded.gather(2, index[:, None, :].expand(N, C, -1)))
    samples = taps[0] + frac[:, None, :] * (taps[1] - taps[0])
    return torch.where(positions.isnan()[:, None, :], torch.full_like(samples, float("nan")), samples)


def _offsets(radius: int, like: Tensor) -> Tensor:
    return torch.linspace(-radius, radius, 2 * radius + 1, dtype=like.dtype, device=like.device)


def _corr_level_samples(level: Tensor, disparity: Tensor, level_index: int, radius: int,
                        sample_rows=grid_sample_rows) -> Tensor:
    """Level [B, H, W1, W_l] sampled at (x - d) / 2**l + dx: [B, H, W1, 2r + 1]."""
    B, _, H, W1 = disparity.shape
    columns = torch.arange(W1, dtype=disparity.dtype, device=disparity.device)
    coords = (columns - disparity).reshape(B * H * W1, 1)  # RAFT-Stereo's coords1 = x - d
    rows = level.reshape(B * H * W1, 1, level.shape[-1])
    return sample_rows(rows, coords / 2**level_index + _offsets(radius, disparity)).view(B, H, W1, 2 * radius + 1)


def corr_pyramid_lookup(pyramid: list, disparity: Tensor, radius: int, sample_rows=grid_sample_rows) -> Tensor:
    """RAFT-Stereo's CorrBlock1D lookup: for each level, grid_sample of the [B*H*W1, 1, 1, W_l] rows at
    (x - d) / 2**l + dx, dx = -r..r, with zero padding and align_corners=True; the levels concatenated.
    sample_rows=gather_rows gives the same samples differentiable to any order."""
    samples = [_corr_level_samples(level, disparity, l, radius, sample_rows) for l, level in enumerate(pyramid)]
    return torch.cat(samples, dim=-1).permute(0, 3, 1, 2)


def volume_pyramid_lookup(pyramid: list, disparity: Tensor, radius: int, corr_pyramid: list = (),
                          corr_disparity: Tensor = None, sample_rows=grid_sample_rows) -> Tensor:
    """IGEV's Combined_Geo_Encoding_Volume lookup: for each level [B, C, D_l, H, W], grid_sample of every pixel's
    [C, 1, D_l] signal at d / 2**l + dx with zero padding and align_corners=True, then, with corr_pyramid, the
    level's correlation row sampled at (x - corr_disparity) / 2**l + dx; the levels concatenated.
    sample_rows=gather_rows gives the same samples differentiable to any order."""
    B, C, _, H, W = pyramid[0].shape
    positions = disparity.reshape(B * H * W, 1)
    samples = []
    for l, level in enumerate(pyramid):
        rows = level.permute(0, 3, 4, 1, 2).reshape(B * H * W, C, level.shape[2])
        geometry = sample_rows(rows, positions / 2**l + _offsets(radius, disparity))
        samples.append(geometry.reshape(B, H, W, C * (2 * radius + 1)))
        if len(corr_pyramid) > 0:
            samples.append(_corr_level_samples(corr_pyramid[l], corr_disparity, l, radius, sample_rows))
    return torch.cat(samples, dim=-1).permute(0, 3, 1, 2)


def corr_lookup_on_the_fly(left: Tensor, right_pyramid: list, disparity: Tensor, radius: int,
                           sample_rows=grid_sample_rows) -> Tensor:
    """The lookup of the correlation pyramid that left and the pooled right features make (RAFT-Stereo's
    CorrBlock1D.corr at each level)."""
    scale = left.shape[1] ** -0.5
    pyramid = [torch.einsum("bchx,bchu->bhxu", left, right) * scale for right in right_pyramid]
    return corr_pyramid_lookup(pyramid, disparity, radius, sample_rows)


class CombinedGeoEncodingVolume:
    """IGEV-Stereo's Combined_Geo_Encoding_Volume (core/geometry.py) as its code builds and samples it: the
    [B*H*W, C, 1, D] geometry view and [B*H*W, 1, 1, W2] correlation rows, avg_pool2d([1, 2]) pyramids, and
    grid_sample(align_corners=True) at disp / 2**i + dx and (coords - disp) / 2**i + dx."""

    def __init__(self, init_fmap1, init_fmap2, geo_volume, num_levels=2, radius=4):
        self.num_levels, self.radius = num_levels, radius
        self.geo_volume_pyramid, self.init_corr_pyramid = [], []
        init_corr = torch.einsum("aijk,aijh->ajkh", init_fmap1, init_fmap2)
        b, h, w, w2 = init_corr.shape
        b, c, d, h, w = geo_volume.shape
        geo_volume = geo_volume.permute(0, 3, 4, 1, 2).reshape(b * h * w, c, 1, d)
        init_corr = init_corr.reshape(b * h * w, 1, 1, w2)
        self.geo_volume_pyramid.append(geo_volume)
        self.init_corr_pyramid.append(init_corr)
        for _ in range(num_levels - 1):
            geo_volume = F.avg_pool2d(geo_volume, [1, 2], stride=[1, 2])
            self.geo_volume_pyramid.append(geo_volume)
            init_corr = F.avg_pool2d(init_corr, [1, 2], stride=[1, 2])
            self.init_corr_pyramid.append(init_corr)

    @staticmethod
    def bilinear_sampler(img, coords):
        H, W = img.shape[-2:]
        xgrid, ygrid = coords.split([1, 1], dim=-1)
        xgrid = 2 * xgrid / (W - 1) - 1
        assert torch.unique(ygrid).numel() == 1 and H == 1  # IGEV's host sync
        return F.grid_sample(img, torch.cat([xgrid, ygrid], dim=-1), align_corners=True)

    def __call__(self, disp, coords):
        r = self.radius
        b, _, h, w = disp.shape
        out_pyramid = []
        for i in range(self.num_levels):
            dx = torch.linspace(-r, r, 2 * r + 1).view(1, 1, 2 * r + 1, 1).to(disp)
            x0 = dx + disp.reshape(b * h * w, 1, 1, 1) / 2**i
            y0 = torch.zeros_like(x0)
            geo_volume = self.bilinear_sampler(self.geo_volume_pyramid[i], torch.cat([x0, y0], dim=-1))
            out_pyramid.append(geo_volume.view(b, h, w, -1))
            init_x0 = coords.reshape(b * h * w, 1, 1, 1) / 2**i - disp.reshape(b * h * w, 1, 1, 1) / 2**i + dx
            init_corr = self.bilinear_sampler(self.init_corr_pyramid[i], torch.cat([init_x0, y0], dim=-1))
            out_pyramid.append(init_corr.view(b, h, w, -1))
        return torch.cat(out_pyramid, dim=-1).permute(0, 3, 1, 2).contiguous().float()
