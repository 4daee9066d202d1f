import math

import pytest
import torch
from conftest import assert_cuda_graphs_match_eager

import msdc_ext
from msdc_ext import reference

# (B, C, H, W1, W2, levels, radius), edge shapes included: W1 = 1, W2 = 1 (levels of width 1 and 0),
# one level, radius 0, B = 1, H = 1, W2 > W1, odd widths, a radius wider than the row.
SHAPES = [
    (2, 4, 3, 9, 9, 3, 2),
    (1, 3, 2, 16, 16, 4, 4),
    (2, 2, 3, 1, 7, 2, 1),  # W1 = 1
    (1, 5, 2, 6, 1, 2, 2),  # W2 = 1: level 1 has width 0
    (3, 2, 1, 7, 11, 1, 0),  # one level, radius 0, H = 1
    (1, 1, 2, 5, 23, 3, 3),  # W2 > W1, odd widths
    (2, 3, 2, 8, 8, 2, 9),  # a radius wider than the row
]


def features(shape, device, dtype=torch.float64, requires_grad=False):
    B, C, H, W1, W2, _, _ = shape
    left = torch.randn(B, C, H, W1, device=device, dtype=dtype, requires_grad=requires_grad)
    right = torch.randn(B, C, H, W2, device=device, dtype=dtype, requires_grad=requires_grad)
    return left, right


def disparities(shape, device, dtype=torch.float64, requires_grad=False):
    """Sub-pixel disparities from -3 to W1 + 3 px: inside the rows, at their ends and past them, no integers
    (the lookup is not differentiable there)."""
    B, _, H, W1, _, _, _ = shape
    d = torch.rand(B, 1, H, W1, device=device, dtype=dtype) * (W1 + 6) - 3
    d = torch.where((d - d.round()).abs() < 1e-3, d + 0.25, d)
    return d.requires_grad_(requires_grad)


def stored(shape, device, dtype=torch.float64):
    """A random pyramid [B, H, W1, W2_l] (not of features: the op must not care)."""
    B, _, H, W1, W2, levels, _ = shape
    return [torch.randn(B, H, W1, W2 // 2**l, device=device, dtype=dtype, requires_grad=True) for l in range(levels)]


@pytest.mark.parametrize("shape", SHAPES)
def test_stored_lookup_matches_grid_sample_forward_and_backward(device, shape):
    radius = shape[-1]
    pyramid, disparity = stored(shape, device), disparities(shape, device, requires_grad=True)
    ours = msdc_ext.corr_pyramid_lookup(pyramid, disparity, radius)
    want = reference.corr_pyramid_lookup(pyramid, disparity, radius)
    assert ours.shape == (shape[0], shape[5] * (2 * radius + 1), shape[2], shape[3])
    torch.testing.assert_close(ours, want, rtol=0, atol=1e-12)
    grad = torch.randn_like(ours)
    inputs = [*pyramid, disparity]
    expected_grads = torch.autograd.grad(want, inputs, grad, materialize_grads=True)  # a 0-wide level is unused
    for got, expected in zip(torch.autograd.grad(ours, inputs, grad), expected_grads):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("shape", SHAPES)
def test_on_the_fly_lookup_matches_the_stored_pyramid(device, shape):
    B, C, H, W1, W2, levels, radius = shape
    left, right = features(shape, device, requires_grad=True)
    disparity = disparities(shape, device, requires_grad=True)
    ours = msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, levels), disparity, radius)
    want = reference.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, levels), disparity, radius)
    through_pyramid = msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(left, right, levels), disparity, radius)
    torch.testing.assert_close(ours, want, rtol=0, atol=1e-12)
    torch.testing.assert_close(ours, through_pyramid, rtol=0, atol=1e-12)
    grad = torch.randn_like(ours)
    inputs = [left, right, disparity]
    expected_grads = torch.autograd.grad(want, inputs, grad, materialize_grads=True)
    for got, expected in zip(torch.autograd.grad(ours, inputs, grad), expected_grads):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)


def test_the_pyramids_follow_raft_stereo():
    left, right = torch.randn(2, 6, 3, 10, dtype=torch.float64), torch.randn(2, 6, 3, 13, dtype=torch.float64)
    pyramid = msdc_ext.corr_pyramid_1d(left, right, 3)
    assert [tuple(level.shape) for level in pyramid] == [(2, 3, 10, 13), (2, 3, 10, 6), (2, 3, 10, 3)]
    exact = torch.einsum("bchx,bchu->bhxu", left, right) / math.sqrt(6)
    torch.testing.assert_close(pyramid[0], exact)
    torch.testing.assert_close(pyramid[1], (exact[..., 0:12:2] + exact[..., 1:12:2]) / 2)
    right_pyramid = msdc_ext.feature_pyramid_1d(right, 3)
    assert [tuple(level.shape) for level in right_pyramid] == [(2, 6, 3, 13), (2, 6, 3, 6), (2, 6, 3, 3)]
    for level, right_level in zip(pyramid, right_pyramid):
        torch.testing.assert_close(level, torch.einsum("bchx,bchu->bhxu", left, right_level) / math.sqrt(6))


def test_positions_outside_the_row_read_zero_and_nan_propagates(device):
    pyramid = [torch.randn(1, 1, 4, 6, device=device, dtype=torch.float64)]
    disparity = torch.tensor([[[[100.0, -100.0, 1e30, float("nan")]]]], device=device, dtype=torch.float64)
    out = msdc_ext.corr_pyramid_lookup(pyramid, disparity, 2)
    assert torch.equal(out[..., :3], torch.zeros_like(out[..., :3])) and out[..., 3].isnan().all()
    # half a pixel off either end of its row (u = x - d = -0.5 and 5.5): half of the end value
    rows = pyramid[0][0, 0]
    edges = torch.tensor([[[[0.5, -4.5, 0, 0]]]], device=device, dtype=torch.float64)
    out = msdc_ext.corr_pyramid_lookup(pyramid, edges, 0)
    torch.testing.assert_close(out[0, 0, 0, :2], torch.stack([rows[0, 0] / 2, rows[1, 5] / 2]))


@pytest.mark.parametrize("on_the_fly", [False, True])
def test_gradcheck(device, on_the_fly):
    shape = (1, 3, 2, 5, 7, 2, 2)
    disparity = disparities(shape, device, requires_grad=True)
    if on_the_fly:
        left, right = features(shape, device, requires_grad=True)

        def op(left, right, disparity):
            return msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, 2), disparity, 2)

        assert torch.autograd.gradcheck(op, (left, right, disparity))
    else:
        assert torch.autograd.gradcheck(lambda *args: msdc_ext.corr_pyramid_lookup(args[:-1], args[-1], 2),
                                        (*stored(shape, device), disparity))


class RecordedOps(torch.utils._python_dispatch.TorchDispatchMode):
    """The msdc_ext ops that run inside, with their arguments."""

    def __init__(self):
        super().__init__()
        self.calls = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func.namespace == "msdc_ext":
            self.calls.append((func.__name__.split(".")[0], args))
        return func(*args, **(kwargs or {}))


def test_only_requested_gradients_are_computed(device):
    shape = (1, 3, 2, 6, 8, 3, 1)
    pyramid = [level.detach() for level in stored(shape, device)]
    pyramid[1].requires_grad_(True)
    disparity = disparities(shape, device)
    out = msdc_ext.corr_pyramid_lookup(pyramid, disparity, 1)
    with RecordedOps() as recorded:
        (grad,) = torch.autograd.grad(out.sum(), [pyramid[1]])
    # level 1's gradient alone (the others get width 0), and no disparity gradient
    assert [(name, args[2]) for name, args in recorded.calls] == [("_corr_pyramid_lookup_backward", [0, 4, 0])]
    exact = [level.detach().clone().requires_grad_(True) for level in pyramid]
    (want,) = torch.autograd.grad(reference.corr_pyramid_lookup(exact, disparity, 1).sum(), [exact[1]])
    torch.testing.assert_close(grad, want, rtol=0, atol=1e-12)
    left, right = (t.detach() for t in features(shape, device))
    right_pyramid = [level.requires_grad_(True) for level in msdc_ext.feature_pyramid_1d(right, 3)]
    grads = torch.autograd.grad(msdc_ext.corr_lookup_on_the_fly(left, right_pyramid, disparity, 1).sum(),
                                right_pyramid)
    exact = [level.detach().clone().requires_grad_(True) for level in right_pyramid]
    wants = torch.autograd.grad(reference.corr_lookup_on_the_fly(left, exact, disparity, 1).sum(), exact)
    for got, expected in zip(grads, wants):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-12)


def test_float32_and_non_contiguous_inputs(device):
    shape = (2, 4, 3, 12, 12, 3, 4)
    pyramid = [level.detach().float().transpose(1, 2).contiguous().transpose(1, 2) for level in stored(shape, device)]
    disparity = disparities(shape, device).float().transpose(2, 3).contiguous().transpose(2, 3)
    assert not disparity.is_contiguous() and not any(level.is_contiguous() for level in pyramid)
    torch.testing.assert_close(msdc_ext.corr_pyramid_lookup(pyramid, disparity, 4),
                               reference.corr_pyramid_lookup(pyramid, disparity, 4), rtol=1e-5, atol=1e-5)
    left, right = (t.float() for t in features(shape, device))
    left_strided = left.transpose(2, 3).contiguous().transpose(2, 3)
    assert not left_strided.is_contiguous()
    right_pyramid = msdc_ext.feature_pyramid_1d(right, 3)
    torch.testing.assert_close(msdc_ext.corr_lookup_on_the_fly(left_strided, right_pyramid, disparity, 4),
                               reference.corr_lookup_on_the_fly(left, right_pyramid, disparity, 4), rtol=1e-5,
                               atol=1e-5)


def test_the_disparity_may_be_any_float_and_the_batch_empty(device):
    shape = (1, 2, 2, 6, 6, 2, 1)
    pyramid = [level.detach() for level in stored(shape, device)]
    disparity = disparities(shape, device)
    want = msdc_ext.corr_pyramid_lookup(pyramid, disparity, 1)
    got = msdc_ext.corr_pyramid_lookup(pyramid, disparity.float(), 1)  # read as float64 for a float64 pyramid
    torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    empty = [torch.randn(0, 2, 6, 6, device=device, requires_grad=True)]
    out = msdc_ext.corr_pyramid_lookup(empty, torch.zeros(0, 1, 2, 6, device=device), 1)
    assert out.shape == (0, 3, 2, 6)
    (grad,) = torch.autograd.grad(out.sum(), empty)
    assert grad.shape == empty[0].shape


def test_backward_is_bitwise_deterministic(device):
    shape = (2, 8, 4, 32, 32, 4, 4)
    left, right = features(shape, device, torch.float32, requires_grad=True)
    disparity = disparities(shape, device, torch.float32, requires_grad=True)
    pyramid = [level.detach().requires_grad_(True) for level in msdc_ext.corr_pyramid_1d(left, right, 4)]
    for op, inputs in ((lambda: msdc_ext.corr_pyramid_lookup(pyramid, disparity, 4), [*pyramid, disparity]),
                       (lambda: msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, 4),
                                                                disparity, 4), [left, right, disparity])):
        grad = torch.randn_like(op())
        first, second = torch.autograd.grad(op(), inputs, grad), torch.autograd.grad(op(), inputs, grad)
        assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_opcheck(device):
    shape = (2, 3, 2, 6, 9, 2, 2)
    pyramid = [level.detach().float().requires_grad_(True) for level in stored(shape, device)]
    disparity = disparities(shape, device, torch.float32)
    left, right = (t.float().requires_grad_(True) for t in features(shape, device))
    right_pyramid = [level.detach().requires_grad_(True) for level in msdc_ext.feature_pyramid_1d(right, 2)]
    ops = torch.ops.msdc_ext
    torch.library.opcheck(ops.corr_pyramid_lookup.default, (pyramid, disparity, 2))
    torch.library.opcheck(ops.corr_lookup_on_the_fly.default, (left, right_pyramid, disparity, 2))
    grad = torch.randn(2, 10, 2, 6, device=device)
    detached = [level.detach() for level in pyramid]
    torch.library.opcheck(ops._corr_pyramid_lookup_backward.default, (grad, disparity, [9, 0], 2))
    torch.library.opcheck(ops._corr_pyramid_lookup_disparity_backward.default, (grad, detached, disparity, 2))
    torch.library.opcheck(ops._corr_lookup_on_the_fly_disparity_backward.default,
                          (grad, left.detach(), [level.detach() for level in right_pyramid], disparity, 2))


def test_torch_compile_fullgraph_matches_eager(device):
    def raft_lookup(left, right, disparity):
        pyramid = msdc_ext.corr_pyramid_1d(left, right, 3)
        stored_samples = msdc_ext.corr_pyramid_lookup(pyramid, disparity, 2)
        on_the_fly = msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, 3), disparity, 2)
        return (stored_samples * 2 + on_the_fly).relu()

    shape = (2, 4, 3, 16, 16, 3, 2)
    left, right = features(shape, device, torch.float32, requires_grad=True)
    disparity = disparities(shape, device, torch.float32, requires_grad=True)
    compiled = torch.compile(raft_lookup, fullgraph=True)
    eager_out, compiled_out = raft_lookup(left, right, disparity), compiled(left, right, disparity)
    torch.testing.assert_close(compiled_out, eager_out)
    grad = torch.randn_like(eager_out)
    inputs = (left, right, disparity)
    for got, want in zip(torch.autograd.grad(compiled_out, inputs, grad), torch.autograd.grad(eager_out, inputs, grad)):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)


def test_bad_inputs(device):
    shape = (1, 2, 2, 5, 5, 2, 1)
    pyramid = [level.detach() for level in stored(shape, device)]
    disparity = disparities(shape, device)
    with pytest.raises(RuntimeError, match="pyramid must have 1 to 8 levels, got 0"):
        msdc_ext.corr_pyramid_lookup([], disparity, 1)
    with pytest.raises(RuntimeError, match="pyramid must have 1 to 8 levels, got 9"):
        msdc_ext.corr_pyramid_lookup(pyramid[:1] * 9, disparity, 1)
    with pytest.raises(RuntimeError, match=r"radius must be an integer in \[0, 64\], got -1"):
        msdc_ext.corr_pyramid_lookup(pyramid, disparity, -1)
    with pytest.raises(RuntimeError, match=r"disparity must be \[B, 1, H, W1\] = \[1, 1, 2, 5\]"):
        msdc_ext.corr_pyramid_lookup(pyramid, disparity[..., :4], 1)
    with pytest.raises(RuntimeError, match=r"pyramid\[1\] must be \[1, 2, 5, W_l\]"):
        msdc_ext.corr_pyramid_lookup([pyramid[0], pyramid[1][:, :1]], disparity, 1)
    with pytest.raises(RuntimeError, match="pyramid's levels must share one dtype and device"):
        msdc_ext.corr_pyramid_lookup([pyramid[0], pyramid[1].float()], disparity, 1)
    with pytest.raises(RuntimeError, match=r"pyramid\[0\] must be a 4-D tensor"):
        msdc_ext.corr_pyramid_lookup([pyramid[0][0]], disparity, 1)
    with pytest.raises(TypeError, match="pyramid must be a list of Tensors, one per level, got Tensor"):
        msdc_ext.corr_pyramid_lookup(pyramid[0], disparity, 1)
    with pytest.raises(TypeError, match="disparity must be a Tensor, got None"):
        msdc_ext.corr_pyramid_lookup(pyramid, None, 1)
    with pytest.raises(TypeError, match="disparity must be a floating-point tensor, got torch.int64"):
        msdc_ext.corr_pyramid_lookup(pyramid, disparity.long(), 1)
    with pytest.raises(TypeError, match="radius must be an int, got the bool True"):
        msdc_ext.corr_pyramid_lookup(pyramid, disparity, True)
    left, right = features(shape, device)
    right_pyramid = msdc_ext.feature_pyramid_1d(right, 2)
    with pytest.raises(RuntimeError, match=r"right_pyramid\[0\] must be \[1, 2, 2, W_l\]"):
        msdc_ext.corr_lookup_on_the_fly(left, [right[:, :1]], disparity, 1)
    with pytest.raises(RuntimeError, match="right_pyramid must have left's dtype and device"):
        msdc_ext.corr_lookup_on_the_fly(left, [level.float() for level in right_pyramid], disparity, 1)
    with pytest.raises(RuntimeError, match="left must be a 4-D tensor"):
        msdc_ext.corr_lookup_on_the_fly(left[0], right_pyramid, disparity, 1)
    with pytest.raises(ValueError, match="levels must be a positive int, got 0"):
        msdc_ext.corr_pyramid_1d(left, right, 0)
    with pytest.raises(ValueError, match=r"left and right must be \[B, C, H, W1\] and \[B, C, H, W2\]"):
        msdc_ext.corr_pyramid_1d(left, right[:, :1], 2)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(2, 16, 8, 45, 45, 4, 4), (1, 32, 5, 100, 130, 2, 3), (2, 8, 3, 33, 17, 3, 0)])
def test_cuda_error_within_twice_pytorchs(dtype, shape):
    """As flash-attention tests: against float64 on the same `dtype` inputs, our error is at most twice PyTorch's,
    forward and backward (the correlations or features and the disparity), for both lookups. PyTorch's path is
    the grid_sample formulation in float32 on the `dtype` inputs, its output and gradients rounded to `dtype`, as
    RAFT-Stereo samples its pyramid in float32."""
    B, C, H, W1, W2, levels, radius = shape
    left, right = features(shape, "cuda", dtype)
    pyramid = [level.to(dtype) for level in msdc_ext.corr_pyramid_1d(left.double(), right.double(), levels)]
    disparity = disparities(shape, "cuda", torch.float32)

    def leaves(*tensors):
        return [t.detach().clone().requires_grad_(True) for t in tensors]

    def error(a, b):
        return (a.double() - b).abs().max().item()

    def stored_lookup(inputs, precision):
        *levels_of_inputs, d = inputs
        if precision is None:
            return msdc_ext.corr_pyramid_lookup(levels_of_inputs, d, radius)
        return reference.corr_pyramid_lookup([level.to(precision) for level in levels_of_inputs], d.to(precision),
                                             radius)

    def on_the_fly_lookup(inputs, precision):
        l, r, d = inputs
        if precision is None:
            return msdc_ext.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, levels), d, radius)
        return reference.corr_lookup_on_the_fly(l.to(precision), msdc_ext.feature_pyramid_1d(r.to(precision), levels),
                                                d.to(precision), radius)

    for lookup, data in ((stored_lookup, [*pyramid, disparity]), (on_the_fly_lookup, [left, right, disparity])):
        ours_inputs, pytorch_inputs, exact_inputs = leaves(*data), leaves(*data), leaves(*data)
        ours = lookup(ours_inputs, None)
        pytorch = lookup(pytorch_inputs, torch.float32).to(dtype)
        exact = lookup(exact_inputs, torch.float64)
        assert ours.dtype == dtype
        assert error(ours, exact) <= 2 * error(pytorch, exact) + 1e-6
        grad = torch.randn_like(exact)
        for got, theirs, want in zip(torch.autograd.grad(ours, ours_inputs, grad.to(dtype)),
                                     torch.autograd.grad(pytorch, pytorch_inputs, grad.to(dtype)),
                                     torch.autograd.grad(exact, exact_inputs, grad)):
            assert error(got, want) <= 2 * error(theirs, want) + 1e-6


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_parity_float64():
    shape = (2, 6, 4, 37, 41, 4, 4)
    left, right = features(shape, "cpu", requires_grad=True)
    disparity = disparities(shape, "cpu", requires_grad=True)
    cuda = [t.detach().cuda().requires_grad_(True) for t in (left, right, disparity)]
    for op in (lambda l, r, d: msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(l, r, 4), d, 4),
               lambda l, r, d: msdc_ext.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, 4), d, 4)):
        on_cpu, on_cuda = op(left, right, disparity), op(*cuda)
        torch.testing.assert_close(on_cuda.cpu(), on_cpu, rtol=0, atol=1e-12)
        grad = torch.randn_like(on_cpu)
        for a, b in zip(torch.autograd.grad(on_cpu, (left, right, disparity), grad),
                        torch.autograd.grad(on_cuda, cuda, grad.cuda())):
            torch.testing.assert_close(b.cpu(), a, rtol=0, atol=1e-10)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def lookup(left, right, disparity):
        pyramid = msdc_ext.corr_pyramid_1d(left, right, 2)
        return msdc_ext.corr_pyramid_lookup(pyramid, disparity, 3).square().mean(dim=1)

    shape = (2, 8, 4, 24, 24, 2, 3)
    left, right = features(shape, "cuda", torch.float32, requires_grad=True)
    assert_cuda_graphs_match_eager(lookup, left, right, disparities(shape, "cuda", torch.float32, requires_grad=True))
