"""upsample_soft_argmin on the CPU, and on CUDA where a GPU is present."""
import pytest
import torch
from conftest import assert_cuda_graphs_match_eager

import msdc_ext
from msdc_ext import reference

# (B, D', H', W', scale), odd sizes, scale 1 and 3 included.
SHAPES = [(2, 5, 3, 4, 4), (1, 3, 2, 5, 2), (1, 4, 3, 3, 3), (1, 1, 1, 1, 4), (2, 6, 4, 7, 1), (1, 12, 5, 9, 4)]


def costs(shape, device, dtype=torch.float64, scale=2.0):
    return (torch.randn(shape, device=device, dtype=torch.float64) * scale).to(dtype).requires_grad_()


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("negate", [True, False])
def test_matches_interpolate_then_soft_argmin(device, shape, negate):
    *low, scale = shape
    cost = costs(low, device)
    ours = msdc_ext.upsample_soft_argmin(cost, scale, negate=negate)
    want = reference.upsample_soft_argmin(cost, scale, negate=negate)
    assert ours.shape == (low[0], scale * low[2], scale * low[3]) and ours.dtype == torch.float64
    torch.testing.assert_close(ours, want, rtol=1e-12, atol=1e-12)
    grad = torch.randn_like(ours)
    torch.testing.assert_close(torch.autograd.grad(ours, cost, grad)[0], torch.autograd.grad(want, cost, grad)[0],
                               rtol=1e-10, atol=1e-12)


def test_float32_and_reduced_precision(device):
    cost = costs((2, 12, 6, 10), device, torch.float32, scale=3.0)
    truth_cost = cost.detach().double().requires_grad_()
    truth = reference.upsample_soft_argmin(truth_cost)
    ours = msdc_ext.upsample_soft_argmin(cost)
    torch.testing.assert_close(ours.double(), truth, rtol=1e-5, atol=1e-4)
    for dtype in (torch.float16, torch.bfloat16):
        low = cost.detach().to(dtype)
        ours_low = msdc_ext.upsample_soft_argmin(low)
        assert ours_low.dtype == torch.float32
        pytorch_low = reference.upsample_soft_argmin(low)
        assert (ours_low.double() - truth).abs().max() <= 2 * (pytorch_low.double() - truth).abs().max() + 1e-6


def test_never_materializes_the_full_volume(device):
    cost = costs((1, 12, 8, 16), device, torch.float32)
    full_volume = 4 * 12 * (4 * 8) * (4 * 16)
    saved = []
    with torch.autograd.graph.saved_tensors_hooks(lambda t: saved.append(t.numel()) or t, lambda t: t):
        msdc_ext.upsample_soft_argmin(cost)
    assert sum(saved) == cost.numel() + 2 * (32 * 64)  # the cost and two per-pixel statistics
    assert sum(saved) < full_volume / 10


def test_large_costs_gradcheck_opcheck_compile_determinism(device):
    big = costs((1, 8, 3, 4), device, torch.float32, scale=1e4)
    assert torch.isfinite(msdc_ext.upsample_soft_argmin(big)).all()
    small = costs((1, 3, 2, 3), device)
    assert torch.autograd.gradcheck(lambda c: msdc_ext.upsample_soft_argmin(c, 2), (small,))
    cost = costs((2, 6, 4, 5), device, torch.float32)
    torch.library.opcheck(torch.ops.msdc_ext.upsample_soft_argmin.default, (cost, 4), {"negate": True})
    compiled = torch.compile(lambda c: msdc_ext.upsample_soft_argmin(c * 2), fullgraph=True)
    torch.testing.assert_close(compiled(cost), msdc_ext.upsample_soft_argmin(cost * 2))
    grad = torch.randn(2, 16, 20, device=device)
    first = torch.autograd.grad(msdc_ext.upsample_soft_argmin(cost), cost, grad)[0]
    second = torch.autograd.grad(msdc_ext.upsample_soft_argmin(cost), cost, grad)[0]
    assert torch.equal(first, second)


def test_module_and_bad_inputs(device):
    cost = costs((1, 4, 2, 3), device)
    assert torch.equal(msdc_ext.UpsampleSoftArgmin(2)(cost), msdc_ext.upsample_soft_argmin(cost, 2))
    with pytest.raises(ValueError, match="scale"):
        msdc_ext.UpsampleSoftArgmin(0)
    with pytest.raises(RuntimeError, match="scale must be a positive integer"):
        msdc_ext.upsample_soft_argmin(cost, 0)
    with pytest.raises(RuntimeError, match="cost must be a 4-D tensor"):
        msdc_ext.upsample_soft_argmin(cost[0])
    with pytest.raises(RuntimeError, match="floating-point"):
        msdc_ext.upsample_soft_argmin(cost.long())


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(2, 48, 16, 32, 4), (1, 7, 5, 9, 3), (3, 24, 8, 8, 2)])
def test_cpu_cuda_parity(dtype, shape):
    *low, scale = shape
    cost = (torch.randn(low, dtype=torch.float64) * 3).to(dtype)
    grad = torch.randn(low[0], scale * low[2], scale * low[3], dtype=torch.float32 if dtype != torch.float64
                       else torch.float64)
    results = []
    for dev in ("cpu", "cuda"):
        c = cost.to(dev).requires_grad_()
        out = msdc_ext.upsample_soft_argmin(c, scale)
        results.append([out, torch.autograd.grad(out, c, grad.to(dev))[0]])
    # reduced precision: both accumulate in fp32, but the bf16/fp16 gradient may round to a neighbouring value
    # (one bf16 ulp is up to 2^-7 relative: 0.0078 was seen on an H200)
    tolerance = {torch.float64: 1e-12, torch.float32: 1e-4, torch.float16: 2e-3, torch.bfloat16: 2e-2}[dtype]
    for cpu, cuda in zip(*results):
        torch.testing.assert_close(cuda.cpu().double(), cpu.double(), rtol=tolerance, atol=tolerance)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_backward_in_batch_chunks():
    """The CUDA backward splits the batch to cap its scratch memory; chunks must not change the result."""
    cost = torch.randn(5, 48, 48, 96, device="cuda", requires_grad=True)  # > one chunk per item pair
    grad = torch.randn(5, 192, 384, device="cuda")
    whole = torch.autograd.grad(msdc_ext.upsample_soft_argmin(cost), cost, grad)[0]
    for b in range(5):
        item = cost[b:b + 1].detach().requires_grad_()
        alone = torch.autograd.grad(msdc_ext.upsample_soft_argmin(item), item, grad[b:b + 1])[0]
        assert torch.equal(alone[0], whole[b])


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def head(cost):
        return msdc_ext.upsample_soft_argmin(cost.tanh() * 5, 4) + 1

    assert_cuda_graphs_match_eager(head, costs((2, 12, 8, 16), "cuda", torch.float32))
