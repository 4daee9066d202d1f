"""Under torch.autocast every op casts as its native PyTorch formulation does under the same autocast (float64 is
never cast), gives that formulation's output dtype, promotes mixed floating dtypes where it takes inputs as they
come, and stays finite on large fp16 costs."""
import pytest
import torch
import torch.nn.functional as F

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


def native_formulations(device):
    """name -> (msdc_ext's op, the native formulation, the input shapes); the lookups' disparity comes last and stays
    float32, as the networks keep it."""
    weight_shape = (3, 8, 3, 3, 3)
    return {
        "cost_volume": (lambda l, r: msdc_ext.cost_volume(l, r, 5), lambda l, r: reference.cost_volume(l, r, 5),
                        [(1, 4, 3, 7)] * 2),
        "gwc_volume": (lambda l, r: msdc_ext.gwc_volume(l, r, 5, 2), lambda l, r: reference.gwc_volume_loop(l, r, 5, 2),
                       [(1, 4, 3, 7)] * 2),
        "concat_volume_conv3d": (lambda l, r, w: msdc_ext.concat_volume_conv3d(l, r, w, 5),
                                 lambda l, r, w: F.conv3d(reference.cost_volume(l, r, 5), w, padding=1),
                                 [(1, 4, 3, 7), (1, 4, 3, 7), weight_shape]),
        "corr_pyramid_lookup": (lambda a, b, d: msdc_ext.corr_pyramid_lookup([a, b], d, 2),
                                lambda a, b, d: reference.corr_pyramid_lookup([a, b], d, 2),
                                [(1, 3, 7, 8), (1, 3, 7, 4), "disparity"]),
        "corr_lookup_on_the_fly": (
            lambda l, r, d: msdc_ext.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, 2), d, 2),
            lambda l, r, d: reference.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, 2), d, 2),
            [(1, 4, 3, 7), (1, 4, 3, 8), "disparity"]),
        "volume_pyramid_lookup": (
            lambda g, a, b, d: msdc_ext.volume_pyramid_lookup(msdc_ext.volume_pyramid_1d(g, 2), d, 2,
                                                              corr_pyramid=[a, b], corr_disparity=d),
            lambda g, a, b, d: reference.volume_pyramid_lookup(msdc_ext.volume_pyramid_1d(g, 2), d, 2, [a, b], d),
            [(1, 2, 9, 3, 7), (1, 3, 7, 7), (1, 3, 7, 3), "disparity"]),
    }


INPUT_DTYPES = ["float32", "float64", "autocast dtype"]


def input_dtype_on(device, name):
    return _autocast(device).fast_dtype if name == "autocast dtype" else getattr(torch, name)


@pytest.mark.parametrize("input_dtype", INPUT_DTYPES)
@pytest.mark.parametrize("name", list(native_formulations("cpu")))
def test_autocast_casts_as_the_native_formulation(device, name, input_dtype):
    ours, native, shapes = native_formulations(device)[name]
    input_dtype = input_dtype_on(device, input_dtype)
    inputs = [torch.rand(1, 1, 3, 7, device=device) * 6 if shape == "disparity"
              else torch.randn(shape, device=device).to(input_dtype) for shape in shapes]
    with _autocast(device):
        got, want = ours(*inputs), native(*inputs)
    assert got.dtype == want.dtype
    if input_dtype == torch.float64:
        assert got.dtype == torch.float64  # never cast
    # the native formulations round to the autocast dtype in places (grid_sample's grid, the correlation's
    # product), where the kernels keep float32
    tolerance = 1e-5 if input_dtype == torch.float64 else 5e-2
    scale = want.double().abs().max().clamp(min=1)
    torch.testing.assert_close(got.double(), want.double(), rtol=0, atol=tolerance * scale)


@pytest.mark.parametrize("input_dtype", INPUT_DTYPES)
def test_autocast_heads_give_the_float32_softmax_disparity(device, input_dtype):
    """The heads' disparity is float32 for float16/bfloat16 costs whatever the autocast (fp16 cannot hold 130.3 px to
    0.1 px): what softmax's float32 policy gives under CUDA autocast. CPU autocast leaves softmax in the cost's
    dtype, so there the native formulation stays in bfloat16 and the heads do not follow it."""
    input_dtype = input_dtype_on(device, input_dtype)
    cost = torch.randn(2, 6, 3, 4, device=device).to(input_dtype)
    with _autocast(device):
        heads = [msdc_ext.soft_argmin(cost), msdc_ext.upsample_soft_argmin(cost, 2)]
        natives = [reference.soft_argmin(cost), reference.upsample_soft_argmin(cost, 2)]
    expected = torch.float64 if input_dtype == torch.float64 else torch.float32
    for head, native in zip(heads, natives):
        assert head.dtype == expected
        if device.type == "cuda" or input_dtype in (torch.float32, torch.float64):
            assert native.dtype == head.dtype
        torch.testing.assert_close(head.double(), native.double(), rtol=0, atol=5e-2 if input_dtype in (
            torch.float16, torch.bfloat16) else 1e-5)
