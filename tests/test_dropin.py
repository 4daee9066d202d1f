"""Drop-in proof: small PSMNet-style and GwcNet-style networks written the way those papers build
them (loop-built volumes, trilinear upsampling of the cost, softmax, disparity regression), and the
same networks with msdc_ext's one-line replacements give the same outputs and gradients."""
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
