"""Drop-in proof: small PSMNet-style and GwcNet-style networks written the way those papers build
them (loop-built volumes, trilinear upsampling of the cost, softmax, disparity regression), and
RAFT-Stereo's CorrBlock1D as its code builds and samples the correlation pyramid, give the same
outputs and gradients with msdc_ext's one-line replacements."""
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import msdc_ext


def psmnet_concat_volume(left, right, max_disp):
    """PSMNet's loop: left features, then right features shifted by i, zero where w < i."""
    B, C, H, W = left.shape
    cost = left.new_zeros(B, 2 * C, max_disp, H, W)
    for i in range(max_disp):
        if i > 0:
            cost[:, :C, i, :, i:] = left[:, :, :, i:]
            cost[:, C:, i, :, i:] = right[:, :, :, :-i]
        else:
            cost[:, :C, i] = left
            cost[:, C:, i] = right
    return cost


def gwcnet_group_volume(left, right, max_disp, groups):
    """GwcNet's loop over disparities of the group-wise mean correlation."""
    B, C, H, W = left.shape

    def correlation(a, b):
        return (a * b).view(B, groups, C // groups, H, a.shape[-1]).mean(dim=2)

    volume = left.new_zeros(B, groups, max_disp, H, W)
    for i in range(max_disp):
        if i > 0:
            volume[:, :, i, :, i:] = correlation(left[:, :, :, i:], right[:, :, :, :-i])
        else:
            volume[:, :, i] = correlation(left, right)
    return volume


def regression_head(cost, max_disp):
    """PSMNet / GwcNet: trilinear upsampling of [B, 1, D/4, H/4, W/4] to full size, softmax over the
    disparities of the cost as is (no negation), then the expectation of the disparity index."""
    H, W = cost.shape[-2:]
    cost = F.interpolate(cost, [max_disp, 4 * H, 4 * W], mode="trilinear", align_corners=False)[:, 0]
    probability = F.softmax(cost, dim=1)
    disparities = torch.arange(max_disp, dtype=cost.dtype, device=cost.device).view(1, max_disp, 1, 1)
    return (probability * disparities).sum(1)


class TinyStereoNet(nn.Module):
    """Features at 1/4, a volume over D/4, one 3D conv to a cost, the regression head."""

    def __init__(self, volume, max_disp=32, channels=8, groups=4, fused=False):
        super().__init__()
        self.volume, self.max_disp, self.groups, self.fused = volume, max_disp, groups, fused
        self.features = nn.Sequential(nn.Conv2d(3, channels, 3, 2, 1), nn.ReLU(),
                                      nn.Conv2d(channels, channels, 3, 2, 1))
        in_channels = 2 * channels if volume == "concat" else groups
        self.aggregate = nn.Sequential(nn.Conv3d(in_channels, 4, 3, 1, 1), nn.ReLU(), nn.Conv3d(4, 1, 3, 1, 1))

    def forward(self, left, right):
        left, right = self.features(left), self.features(right)
        D = self.max_disp // 4
        if self.volume == "concat":
            volume = (msdc_ext.cost_volume(left, right, D) if self.fused else psmnet_concat_volume(left, right, D))
        else:
            volume = (msdc_ext.gwc_volume(left, right, D, self.groups) if self.fused
                      else gwcnet_group_volume(left, right, D, self.groups))
        cost = self.aggregate(volume)
        if self.fused:
            return msdc_ext.upsample_soft_argmin(cost[:, 0], 4, negate=False)
        return regression_head(cost, self.max_disp)


@pytest.mark.parametrize("volume", ["concat", "gwc"])
def test_fused_ops_leave_outputs_and_gradients_unchanged(device, volume):
    torch.manual_seed(0)
    original = TinyStereoNet(volume).double().to(device)
    ported = TinyStereoNet(volume, fused=True).double().to(device)
    ported.load_state_dict(original.state_dict())
    left = torch.rand(2, 3, 32, 48, dtype=torch.float64, device=device, requires_grad=True)
    right = torch.rand(2, 3, 32, 48, dtype=torch.float64, device=device, requires_grad=True)
    target = torch.rand(2, 32, 48, dtype=torch.float64, device=device) * 31
    results = []
    for net in (original, ported):
        disparity = net(left, right)
        loss = F.smooth_l1_loss(disparity, target)
        grads = torch.autograd.grad(loss, [left, right, *net.parameters()])
        results.append((disparity, grads))
    (want, want_grads), (got, got_grads) = results
    assert got.shape == (2, 32, 48)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for a, b in zip(got_grads, want_grads):
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-12)


def test_the_fused_head_saves_less_for_backward(device):
    cost = torch.randn(1, 1, 12, 8, 16, device=device, requires_grad=True)
    sizes = {}
    for name, head in (("pytorch", lambda c: regression_head(c, 48)),
                       ("fused", lambda c: msdc_ext.upsample_soft_argmin(c[:, 0], 4, negate=False))):
        saved = []

        def pack(tensor, saved=saved):
            saved.append(tensor.numel())
            return tensor

        with torch.autograd.graph.saved_tensors_hooks(pack, lambda tensor: tensor):
            head(cost)
        sizes[name] = sum(saved)
    assert sizes["fused"] * 10 < sizes["pytorch"]  # the cost and two per-pixel statistics vs the volume


def raft_bilinear_sampler(rows, coords):
    """RAFT-Stereo's sampler for the 1-D case: rows [N, 1, 1, W], coords [N, 1, K, 2] in pixels (y = 0)."""
    width = rows.shape[-1]
    xgrid, ygrid = coords.split([1, 1], dim=-1)
    xgrid = 2 * xgrid / (width - 1) - 1
    return F.grid_sample(rows, torch.cat([xgrid, ygrid], dim=-1), align_corners=True)


class RaftCorrBlock1D:
    """RAFT-Stereo's CorrBlock1D: the all-pairs correlation of the two feature maps, divided by sqrt(C), pooled
    along W2 into a pyramid; a call samples 2r + 1 values per level around coords1 (= x - d), level by level."""

    def __init__(self, fmap1, fmap2, num_levels=4, radius=4):
        self.num_levels, self.radius = num_levels, radius
        B, D, H, W1 = fmap1.shape
        corr = torch.einsum("aijk,aijh->ajkh", fmap1, fmap2) / torch.sqrt(torch.tensor(D).float())
        corr = corr.reshape(B * H * W1, 1, 1, fmap2.shape[-1])
        self.corr_pyramid = [corr]
        for _ in range(num_levels):
            corr = F.avg_pool2d(corr, [1, 2], stride=[1, 2])
            self.corr_pyramid.append(corr)

    def __call__(self, coords):
        r = self.radius
        coords = coords[:, :1].permute(0, 2, 3, 1)
        batch, h1, w1, _ = coords.shape
        out_pyramid = []
        for i in range(self.num_levels):
            dx = torch.linspace(-r, r, 2 * r + 1, dtype=coords.dtype).view(2 * r + 1, 1)
            x0 = dx + coords.reshape(batch * h1 * w1, 1, 1, 1) / 2**i
            coords_lvl = torch.cat([x0, torch.zeros_like(x0)], dim=-1)
            corr = raft_bilinear_sampler(self.corr_pyramid[i], coords_lvl)
            out_pyramid.append(corr.view(batch, h1, w1, -1))
        return torch.cat(out_pyramid, dim=-1).permute(0, 3, 1, 2).contiguous()


class PortedCorrBlock1D(RaftCorrBlock1D):
    """The same block, its lookup swapped for msdc_ext's (coords1 = x - d, so d = coords0 - coords1)."""

    def __call__(self, coords):
        batch, _, h1, w1 = coords.shape
        pyramid = [level.view(batch, h1, w1, -1) for level in self.corr_pyramid[:self.num_levels]]
        coords0 = torch.arange(w1, dtype=coords.dtype).view(1, 1, 1, w1)
        return msdc_ext.corr_pyramid_lookup(pyramid, coords0 - coords[:, :1], self.radius)


def test_raft_stereo_corr_block_keeps_its_outputs_and_gradients():
    """RAFT-Stereo's default block at one of its update iterations: coords1 = coords0 + flow (the flow is x only,
    negative disparity, detached as RAFT-Stereo detaches it), some positions past either end of the rows."""
    torch.manual_seed(0)
    fmap1 = torch.randn(2, 16, 5, 24, dtype=torch.float64, requires_grad=True)
    fmap2 = torch.randn(2, 16, 5, 24, dtype=torch.float64, requires_grad=True)
    coords0 = torch.stack(torch.meshgrid(torch.arange(24.0), torch.arange(5.0), indexing="xy")).double()
    flow = torch.zeros(2, 2, 5, 24, dtype=torch.float64)
    flow[:, 0] = -(torch.rand(2, 5, 24, dtype=torch.float64) * 30 - 3)
    coords1 = (coords0[None] + flow).detach()
    results = []
    for block in (RaftCorrBlock1D, PortedCorrBlock1D):
        corr = block(fmap1, fmap2, num_levels=4, radius=4)(coords1)
        weights = torch.linspace(-1, 1, corr.shape[1], dtype=torch.float64).view(1, -1, 1, 1)
        results.append((corr, torch.autograd.grad((corr * weights).square().sum(), (fmap1, fmap2))))
    (want, want_grads), (got, got_grads) = results
    assert got.shape == (2, 36, 5, 24)
    torch.testing.assert_close(got, want, rtol=1e-10, atol=1e-10)
    for a, b in zip(got_grads, want_grads):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-10)


def test_raft_stereo_alt_block_is_the_on_the_fly_lookup():
    """The "alt" blocks correlate at the sampled positions only: corr_lookup_on_the_fly gives CorrBlock1D's values,
    with the pyramid's pooling moved onto the right features."""
    torch.manual_seed(1)
    fmap1, fmap2 = (torch.randn(1, 8, 3, 20, dtype=torch.float64, requires_grad=True) for _ in range(2))
    coords1 = torch.arange(20.0, dtype=torch.float64).view(1, 1, 1, 20) - torch.rand(1, 1, 3, 20).double() * 12
    coords1 = torch.cat([coords1, torch.zeros_like(coords1)], dim=1)
    want = RaftCorrBlock1D(fmap1, fmap2, num_levels=3, radius=3)(coords1)
    disparity = torch.arange(20.0, dtype=torch.float64).view(1, 1, 1, 20) - coords1[:, :1]
    got = msdc_ext.corr_lookup_on_the_fly(fmap1, msdc_ext.feature_pyramid_1d(fmap2, 3), disparity, 3)
    # CorrBlock1D divides by a float32 sqrt(C): 2e-8 relative from the exact one
    torch.testing.assert_close(got, want, rtol=1e-7, atol=1e-7)
    grads = torch.autograd.grad(got.square().sum(), (fmap1, fmap2))
    want_grads = torch.autograd.grad(want.square().sum(), (fmap1, fmap2))
    for a, b in zip(grads, want_grads):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
