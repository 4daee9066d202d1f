import pytest
import torch
from conftest import assert_cuda_graphs_match_eager, misaligned

import msdc_ext
from msdc_ext import reference

# (B, D, H, W), edge shapes included: D = 1, W = 1, H = 1, B = 1, pixel counts off the tile size.
SHAPES = [(2, 7, 3, 5), (1, 1, 4, 4), (3, 16, 1, 1), (1, 48, 17, 31), (2, 5, 1, 300), (1, 192, 4, 9)]


def costs(shape, device, dtype=torch.float64, scale=3.0, requires_grad=False):
    cost = (torch.randn(shape, device=device, dtype=torch.float64) * scale).to(dtype)
    return cost.requires_grad_(requires_grad)


def assert_matches_reference(cost):
    ours = msdc_ext.soft_argmin(cost)
    want = reference.soft_argmin(cost)
    torch.testing.assert_close(ours, want)
    grad = torch.randn_like(ours)
    torch.testing.assert_close(torch.autograd.grad(ours, cost, grad)[0], torch.autograd.grad(want, cost, grad)[0])


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("negate", [True, False])
def test_forward_backward_match_reference_float64(device, shape, negate):
    cost = costs(shape, device, requires_grad=True)
    ours = msdc_ext.soft_argmin(cost, negate=negate)
    want = reference.soft_argmin(cost, negate=negate)
    assert ours.shape == (shape[0], shape[2], shape[3]) and ours.dtype == torch.float64
    torch.testing.assert_close(ours, want, rtol=1e-12, atol=1e-12)
    grad = torch.randn_like(ours)
    (got,) = torch.autograd.grad(ours, cost, grad)
    (expected,) = torch.autograd.grad(want, cost, grad)
    torch.testing.assert_close(got, expected, rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("shape", SHAPES)
def test_float32_close_to_float64_reference(device, shape):
    cost = costs(shape, device, torch.float32, requires_grad=True)
    ours = msdc_ext.soft_argmin(cost)
    truth_cost = cost.detach().double().requires_grad_(True)
    truth = reference.soft_argmin(truth_cost)
    torch.testing.assert_close(ours.double(), truth, rtol=1e-5, atol=1e-5 * shape[1])
    grad = torch.randn_like(ours)
    (got,) = torch.autograd.grad(ours, cost, grad)
    (expected,) = torch.autograd.grad(truth, truth_cost, grad.double())
    torch.testing.assert_close(got.double(), expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reduced_precision_error_within_twice_pytorch(device, dtype):
    """flash-attention's rule: our error against float64 at most 2x PyTorch's own in that dtype."""
    cost = costs((2, 64, 16, 24), device, dtype, requires_grad=True)
    truth_cost = cost.detach().double().requires_grad_(True)
    truth = reference.soft_argmin(truth_cost)
    ours = msdc_ext.soft_argmin(cost)
    assert ours.dtype == torch.float32
    pytorch_cost = cost.detach().clone().requires_grad_(True)
    pytorch = reference.soft_argmin(pytorch_cost)
    ours_error = (ours.double() - truth).abs().max()
    pytorch_error = (pytorch.double() - truth).abs().max()
    assert ours_error <= 2 * pytorch_error + 1e-6

    grad = torch.randn_like(truth)
    (ours_grad,) = torch.autograd.grad(ours, cost, grad.float())
    (pytorch_grad,) = torch.autograd.grad(pytorch, pytorch_cost, grad.to(dtype))
    (truth_grad,) = torch.autograd.grad(truth, truth_cost, grad)
    assert (ours_grad.double() - truth_grad).abs().max() <= 2 * (pytorch_grad.double() - truth_grad).abs().max() + 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
def test_large_costs_stay_finite(device, dtype):
    cost = torch.tensor([1e4, -1e4, 3.0, 1e4], device=device).view(1, 4, 1, 1).repeat(2, 1, 3, 3).to(dtype)
    cost.requires_grad_(True)
    disparity = msdc_ext.soft_argmin(cost)  # softmax(-cost) puts everything on d = 1
    torch.testing.assert_close(disparity, torch.ones(2, 3, 3, device=device))
    (grad,) = torch.autograd.grad(disparity.sum(), cost)
    assert torch.isfinite(grad).all()
    big = costs((2, 32, 5, 7), device, dtype, scale=1e4)
    assert torch.isfinite(msdc_ext.soft_argmin(big)).all()


def test_non_finite_costs(device):
    inf, nan = float("inf"), float("nan")
    cost = torch.tensor([
        [0.0, -inf, -inf, 5.0],  # two -inf costs: +inf scores share the probability
        [inf, inf, inf, inf],  # every score -inf: uniform
        [inf, 1.0, inf, 2.0],  # +inf costs get no probability
        [0.0, nan, 1.0, 2.0],  # NaN propagates
    ], device=device).T.reshape(1, 4, 1, 4).contiguous().requires_grad_(True)
    disparity = msdc_ext.soft_argmin(cost)
    expected_finite = torch.tensor([1.5, 1.5, 1 + torch.sigmoid(torch.tensor(-1.0)).item() * 2], device=device)
    torch.testing.assert_close(disparity[0, 0, :3], expected_finite)
    assert torch.isnan(disparity[0, 0, 3])
    (grad,) = torch.autograd.grad(disparity[0, 0, :3].sum(), cost)
    assert torch.isfinite(grad[..., :3]).all() and torch.isnan(grad[..., 3]).all()
    assert torch.equal(grad[0, :, 0, :2], torch.zeros(4, 2, device=device))  # locally constant there


@pytest.mark.parametrize("layout", ["transposed", "sliced", "channels_last"])
def test_non_contiguous_inputs(device, layout):
    if layout == "transposed":
        cost = costs((2, 9, 11, 6), device).transpose(2, 3)
    elif layout == "sliced":
        cost = costs((2, 18, 6, 11), device)[:, ::2]
    else:
        cost = costs((2, 9, 6, 11), device).to(memory_format=torch.channels_last)
    assert not cost.is_contiguous()
    cost.requires_grad_(True)
    assert_matches_reference(cost)


@pytest.mark.parametrize("shape", [(0, 4, 3, 3), (2, 4, 0, 3), (2, 4, 3, 0)])
def test_empty_inputs(device, shape):
    cost = costs(shape, device, requires_grad=True)
    out = msdc_ext.soft_argmin(cost)
    assert out.shape == (shape[0], shape[2], shape[3])
    (grad,) = torch.autograd.grad(out.sum(), cost)
    assert grad.shape == cost.shape


@pytest.mark.parametrize("negate", [True, False])
def test_gradcheck(device, negate):
    cost = costs((2, 6, 3, 4), device, requires_grad=True)
    assert torch.autograd.gradcheck(lambda c: msdc_ext.soft_argmin(c, negate=negate), (cost,))


def test_autograd_saves_no_probability_volume(device):
    cost = costs((2, 24, 8, 10), device, torch.float32, requires_grad=True)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t, lambda t: t):
        msdc_ext.soft_argmin(cost)
    pixels = 2 * 8 * 10
    assert sum(saved) == cost.numel() + 2 * pixels  # the cost, the disparity and the log-sum-exp


@pytest.mark.parametrize("negate", [True, False])
def test_opcheck(device, negate):
    cost = costs((2, 7, 4, 5), device, torch.float32, requires_grad=True)
    torch.library.opcheck(torch.ops.msdc_ext.soft_argmin.default, (cost,), {"negate": negate})
    disparity, logsumexp = torch.ops.msdc_ext.soft_argmin(cost.detach(), negate=negate)
    grad = torch.randn_like(disparity)
    torch.library.opcheck(torch.ops.msdc_ext._soft_argmin_backward.default,
                          (grad, cost.detach(), disparity, logsumexp, negate))


def test_torch_compile_fullgraph_matches_eager(device):
    def head(cost):
        return msdc_ext.soft_argmin(cost * 2 - 1) * 4

    cost = costs((2, 12, 6, 10), device, torch.float32, requires_grad=True)
    compiled = torch.compile(head, fullgraph=True)
    eager_out = head(cost)
    compiled_out = compiled(cost)
    torch.testing.assert_close(compiled_out, eager_out)
    grad = torch.randn_like(eager_out)
    torch.testing.assert_close(torch.autograd.grad(compiled_out, cost, grad)[0],
                               torch.autograd.grad(eager_out, cost, grad)[0])


def test_backward_is_bitwise_deterministic(device):
    cost = costs((2, 48, 20, 30), device, torch.float32, requires_grad=True)
    grad = torch.randn(2, 20, 30, device=device)
    first = torch.autograd.grad(msdc_ext.soft_argmin(cost), cost, grad)[0]
    second = torch.autograd.grad(msdc_ext.soft_argmin(cost), cost, grad)[0]
    assert torch.equal(first, second)


def test_module_wrapper(device):
    cost = costs((1, 5, 2, 3), device)
    assert torch.equal(msdc_ext.SoftArgmin(negate=False)(cost), msdc_ext.soft_argmin(cost, negate=False))
    assert "negate=False" in repr(msdc_ext.SoftArgmin(negate=False))


def test_bad_inputs(device):
    cost = costs((2, 4, 3, 3), device)
    with pytest.raises(RuntimeError, match="cost must be a 4-D tensor"):
        msdc_ext.soft_argmin(cost[0])
    with pytest.raises(RuntimeError, match="floating-point"):
        msdc_ext.soft_argmin(cost.long())
    with pytest.raises(RuntimeError, match="at least one disparity"):
        msdc_ext.soft_argmin(cost[:, :0])
    disparity, logsumexp = torch.ops.msdc_ext.soft_argmin(cost)
    with pytest.raises(RuntimeError, match="grad_disparity must have shape"):
        torch.ops.msdc_ext._soft_argmin_backward(disparity[:, :1], cost, disparity, logsumexp, True)
    with pytest.raises(RuntimeError, match="must be Double"):
        torch.ops.msdc_ext._soft_argmin_backward(disparity.float(), cost, disparity, logsumexp, True)


@pytest.mark.parametrize("aligned", [True, False])
def test_misaligned_storage_offset(device, aligned):
    cost = costs((2, 10, 4, 16), device, torch.float32)
    if not aligned:
        cost = misaligned(cost)
        assert cost.is_contiguous() and cost.data_ptr() % 16 != 0
    cost.requires_grad_(True)
    assert_matches_reference(cost)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(2, 48, 16, 64), (1, 192, 7, 37), (3, 5, 9, 128)])
@pytest.mark.parametrize("negate", [True, False])
def test_cpu_cuda_parity(dtype, shape, negate):
    cost = costs(shape, "cpu", dtype, requires_grad=True)
    cost_cuda = cost.detach().cuda().requires_grad_(True)
    cpu = msdc_ext.soft_argmin(cost, negate=negate)
    cuda = msdc_ext.soft_argmin(cost_cuda, negate=negate)
    assert cuda.dtype == cpu.dtype
    tolerance = {"rtol": 1e-10, "atol": 1e-10} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-4}
    torch.testing.assert_close(cuda.cpu(), cpu, **tolerance)
    grad = torch.randn_like(cpu)
    cpu_grad = torch.autograd.grad(cpu, cost, grad)[0]
    cuda_grad = torch.autograd.grad(cuda, cost_cuda, grad.cuda())[0]
    if dtype in (torch.float16, torch.bfloat16):  # one rounding to the storage dtype
        tolerance = {"rtol": 2 ** -7, "atol": 1e-3}
    torch.testing.assert_close(cuda_grad.cpu(), cpu_grad, **tolerance)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def head(cost):
        return msdc_ext.soft_argmin(cost.tanh() * 5) + 1

    assert_cuda_graphs_match_eager(head, costs((2, 24, 16, 32), "cuda", torch.float32, requires_grad=True))
