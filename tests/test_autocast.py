"""Under torch.autocast the ops take reduced-precision inputs as they come (accumulating in fp32),
promote mixed floating dtypes, and stay finite on large fp16 costs."""
import pytest
import torch

import msdc_ext
from msdc_ext import reference


def _autocast(device):
    return torch.autocast(device.type, dtype=torch.bfloat16 if device.type == "cpu" else torch.float16)


def test_volumes_keep_the_input_dtype(device):
    left = torch.randn(1, 8, 4, 9, device=device)
    with _autocast(device):
        features = torch.nn.functional.conv2d(left, torch.randn(8, 8, 1, 1, device=device))  # autocast output
        low = features.dtype
        assert low in (torch.bfloat16, torch.float16)
        assert msdc_ext.cost_volume(features, features, 5).dtype == low
        assert msdc_ext.gwc_volume(features, features, 5, 4).dtype == low
        mixed = msdc_ext.cost_volume(features, left, 5)  # promoted, not rejected
    assert mixed.dtype == torch.float32
    torch.testing.assert_close(mixed, reference.cost_volume_loop(features.float(), left, 5))


def test_disparity_heads_give_float32(device):
    cost = torch.randn(2, 16, 4, 6, device=device)
    with _autocast(device):
        low = cost.to(torch.bfloat16 if device.type == "cpu" else torch.float16)
        disparity = msdc_ext.soft_argmin(low)
        upsampled = msdc_ext.upsample_soft_argmin(low, 2)
    assert disparity.dtype == torch.float32
    torch.testing.assert_close(disparity, reference.soft_argmin(low.double()).float(), rtol=1e-4, atol=1e-4)
    assert upsampled.dtype == torch.float32


@pytest.mark.parametrize("magnitude", [1e3, 3e4])
@pytest.mark.parametrize("head", ["soft_argmin", "upsample_soft_argmin"])
def test_large_fp16_costs_have_no_nan(device, magnitude, head):
    cost = (torch.randn(2, 24, 5, 7, device=device) * magnitude).clamp(-6e4, 6e4).half().requires_grad_()
    op, ref = getattr(msdc_ext, head), getattr(reference, head)
    with _autocast(device):
        disparity = op(cost)
    (grad,) = torch.autograd.grad(disparity.sum(), cost)
    assert torch.isfinite(disparity).all() and torch.isfinite(grad).all()
    # the float64 head on the same fp16 values is the truth (fp16 rounding creates ties, shared equally)
    truth = ref(cost.detach().double())
    assert torch.isfinite(truth).all()
    # upsampling interpolates scores of magnitude 3e4 in fp32 (rounding ~2e-3 in the score), which moved the
    # disparity by 1.7e-4 px on an H200; the plain head sees the fp16 scores exactly
    torch.testing.assert_close(disparity.double(), truth, atol=1e-3 if head == "upsample_soft_argmin" else 1e-4, rtol=0)


def test_compile_under_autocast(device):
    features = torch.randn(1, 4, 3, 8, device=device).to(torch.bfloat16)
    compiled = torch.compile(lambda l, r: msdc_ext.cost_volume(l, r, 4).float().mean(1), fullgraph=True)
    with _autocast(device):
        got = compiled(features, features)
    torch.testing.assert_close(got, msdc_ext.cost_volume(features, features, 4).float().mean(1))
