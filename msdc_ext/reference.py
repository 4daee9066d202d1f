"""Pure-PyTorch versions of every msdc_ext op: the truth for the tests and the baseline for
the benchmarks. They are written the way stereo repos write them, not for speed."""
import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = ["cost_volume_loop", "cost_volume", "gwc_volume_loop", "correlation_volume_loop", "soft_argmin",
           "upsample_soft_argmin", "concat_volume_conv3d", "corr_pyramid_lookup", "corr_lookup_on_the_fly"]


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


def corr_pyramid_lookup(pyramid: list, disparity: Tensor, radius: int) -> Tensor:
    """RAFT-Stereo's CorrBlock1D lookup: for each level, grid_sample of the [B*H*W1, 1, 1, W_l] rows at
    (x - d) / 2**l + dx, dx = -r..r, with zero padding and align_corners=True; the levels concatenated."""
    B, _, H, W1 = disparity.shape
    columns = torch.arange(W1, dtype=disparity.dtype, device=disparity.device)
    coords = (columns - disparity).reshape(B * H * W1, 1, 1, 1)  # RAFT-Stereo's coords1 = x - d
    dx = torch.linspace(-radius, radius, 2 * radius + 1, dtype=disparity.dtype, device=disparity.device)
    samples = []
    for level_index, level in enumerate(pyramid):
        width = level.shape[-1]
        if width == 0:  # a level pooled away: nothing to read
            samples.append(level.new_zeros(B, H, W1, 2 * radius + 1))
            continue
        # one zero column more: a width of 1 can then be normalized, and zero padding reads the same
        rows = F.pad(level.reshape(B * H * W1, 1, 1, width), (0, 1))
        x0 = dx.view(2 * radius + 1, 1) + coords / 2**level_index
        grid = torch.cat([2 * x0 / width - 1, torch.zeros_like(x0)], dim=-1).to(level.dtype)
        sampled = F.grid_sample(rows, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        samples.append(sampled.view(B, H, W1, 2 * radius + 1))
    return torch.cat(samples, dim=-1).permute(0, 3, 1, 2)


def corr_lookup_on_the_fly(left: Tensor, right_pyramid: list, disparity: Tensor, radius: int) -> Tensor:
    """The lookup of the correlation pyramid that left and the pooled right features make (RAFT-Stereo's
    CorrBlock1D.corr at each level)."""
    scale = left.shape[1] ** -0.5
    pyramid = [torch.einsum("bchx,bchu->bhxu", left, right) * scale for right in right_pyramid]
    return corr_pyramid_lookup(pyramid, disparity, radius)
