import pytest
import torch
from conftest import assert_cuda_graphs_match_eager, misaligned

import msdc_ext
from msdc_ext import reference

# (B, C, H, W, D), edge shapes included: D > W, D = 1, W = 1, H = 1, B = 1.
SHAPES = [
    (2, 3, 5, 7, 4),
    (1, 4, 6, 9, 9),
    (2, 2, 3, 4, 11),  # D > W
    (3, 1, 2, 5, 1),  # D = 1
    (1, 2, 4, 1, 3),  # W = 1
    (1, 1, 1, 1, 1),
    (2, 5, 1, 16, 5),  # H = 1
    (1, 8, 12, 33, 17),
]


def features(shape, device, dtype=torch.float64, requires_grad=False):
    B, C, H, W, _ = shape
    left = torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=requires_grad)
    right = torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=requires_grad)
    return left, right


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("mask_left", [True, False])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_forward_backward_match_references(device, shape, mask_left, dtype):
    left, right = features(shape, device, dtype, requires_grad=True)
    D = shape[-1]
    ours = msdc_ext.cost_volume(left, right, D, mask_left=mask_left)
    loop = reference.cost_volume_loop(left, right, D, mask_left=mask_left)
    vectorized = reference.cost_volume(left, right, D, mask_left=mask_left)
    assert ours.shape == (shape[0], 2 * shape[1], D, shape[2], shape[3])
    assert torch.equal(ours, loop) and torch.equal(ours, vectorized)  # a pure copy: exact

    grad = torch.randn_like(ours)
    ours_grads = torch.autograd.grad(ours, (left, right), grad)
    loop_grads = torch.autograd.grad(loop, (left, right), grad)
    for got, want in zip(ours_grads, loop_grads):
        torch.testing.assert_close(got, want)


def test_masking_conventions(device):
    left = torch.arange(1.0, 4.0, device=device).view(1, 1, 1, 3)
    right = 10 * left
    masked = msdc_ext.cost_volume(left, right, 2)[0, :, :, 0]
    unmasked = msdc_ext.cost_volume(left, right, 2, mask_left=False)[0, :, :, 0]
    # [2C, D, W]: d = 1 shifts right by one and zeroes w = 0.
    expected_right = torch.tensor([[10.0, 20, 30], [0, 10, 20]], device=device)
    assert torch.equal(masked[1], expected_right) and torch.equal(unmasked[1], expected_right)
    assert torch.equal(masked[0], torch.tensor([[1.0, 2, 3], [0, 2, 3]], device=device))
    assert torch.equal(unmasked[0], torch.tensor([[1.0, 2, 3], [1, 2, 3]], device=device))


@pytest.mark.parametrize("layout", ["transposed", "sliced", "channels_last", "expanded"])
def test_non_contiguous_inputs(device, layout):
    B, C, H, W, D = 2, 3, 6, 10, 5
    if layout == "transposed":
        left = torch.randn(B, C, W, H, device=device).transpose(2, 3)
        right = torch.randn(B, C, W, H, device=device).transpose(2, 3)
    elif layout == "sliced":
        left = torch.randn(B, C, H, 2 * W, device=device)[..., ::2]
        right = torch.randn(B, C + 2, H, W, device=device)[:, 1:-1]
    elif layout == "channels_last":
        left = torch.randn(B, C, H, W, device=device).to(memory_format=torch.channels_last)
        right = torch.randn(B, C, H, W, device=device).to(memory_format=torch.channels_last)
    else:
        left = torch.randn(1, C, H, W, device=device).expand(B, C, H, W)
        right = torch.randn(B, C, H, 1, device=device).expand(B, C, H, W)
    assert not left.is_contiguous()
    left.requires_grad_(True)
    right.requires_grad_(True)
    ours = msdc_ext.cost_volume(left, right, D)
    want = reference.cost_volume_loop(left.contiguous(), right.contiguous(), D)
    assert torch.equal(ours, want)
    grad = torch.randn_like(ours)
    for got, expected in zip(torch.autograd.grad(ours, (left, right), grad),
                             torch.autograd.grad(reference.cost_volume_loop(left, right, D), (left, right), grad)):
        torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("shape", [(0, 3, 4, 5, 2), (2, 0, 4, 5, 2), (2, 3, 0, 5, 2), (2, 3, 4, 0, 2)])
def test_empty_inputs(device, shape):
    left, right = features(shape, device, requires_grad=True)
    out = msdc_ext.cost_volume(left, right, shape[-1])
    assert out.shape == (shape[0], 2 * shape[1], shape[-1], shape[2], shape[3])
    grad_left, grad_right = torch.autograd.grad(out.sum(), (left, right))
    assert grad_left.shape == left.shape and grad_right.shape == right.shape


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reduced_precision_is_exact(device, dtype):
    left, right = features((2, 4, 5, 9, 6), device, dtype, requires_grad=True)
    ours = msdc_ext.cost_volume(left, right, 6)
    assert ours.dtype == dtype
    assert torch.equal(ours, reference.cost_volume_loop(left, right, 6))
    grad = torch.randn_like(ours)
    got = torch.autograd.grad(ours, (left, right), grad)
    want = torch.autograd.grad(reference.cost_volume_loop(left.double(), right.double(), 6), (left, right),
                               grad.double())
    for g, w in zip(got, want):  # fp32 accumulation, one rounding at the end
        torch.testing.assert_close(g.double(), w.double(), atol=0,
                                   rtol=2 ** -7 if dtype == torch.bfloat16 else 2 ** -10)


@pytest.mark.parametrize("mask_left", [True, False])
def test_gradcheck_and_gradgradcheck(device, mask_left):
    left, right = features((2, 2, 3, 5, 7), device, requires_grad=True)
    fn = lambda l, r: msdc_ext.cost_volume(l, r, 7, mask_left=mask_left)  # noqa: E731
    assert torch.autograd.gradcheck(fn, (left, right))
    assert torch.autograd.gradgradcheck(fn, (left, right))


def test_only_requested_gradients_are_returned(device):
    left, right = features((1, 2, 3, 4, 3), device)
    right.requires_grad_(True)
    out = msdc_ext.cost_volume(left, right, 3)
    (grad_right,) = torch.autograd.grad(out.sum(), (right,))
    assert left.grad is None and grad_right.shape == right.shape


@pytest.mark.parametrize("mask_left", [True, False])
def test_opcheck(device, mask_left):
    left, right = features((2, 3, 4, 6, 5), device, torch.float32, requires_grad=True)
    torch.library.opcheck(torch.ops.msdc_ext.cost_volume.default, (left, right, 5), {"mask_left": mask_left})
    grad = torch.randn(2, 6, 5, 4, 6, device=device, requires_grad=True)
    torch.library.opcheck(torch.ops.msdc_ext._cost_volume_backward.default, (grad, mask_left))


def test_torch_compile_fullgraph_matches_eager(device):
    def head(left, right):
        return msdc_ext.cost_volume(left * 2, right, 6).relu().mean(dim=1)

    left, right = features((2, 3, 5, 8, 6), device, torch.float32, requires_grad=True)
    compiled = torch.compile(head, fullgraph=True)
    eager_out = head(left, right)
    compiled_out = compiled(left, right)
    torch.testing.assert_close(compiled_out, eager_out)
    grad = torch.randn_like(eager_out)
    for got, want in zip(torch.autograd.grad(compiled_out, (left, right), grad),
                         torch.autograd.grad(eager_out, (left, right), grad)):
        torch.testing.assert_close(got, want)


def test_backward_is_bitwise_deterministic(device):
    left, right = features((2, 8, 16, 40, 24), device, torch.float32, requires_grad=True)
    grad = torch.randn(2, 16, 24, 16, 40, device=device)
    first = torch.autograd.grad(msdc_ext.cost_volume(left, right, 24), (left, right), grad)
    second = torch.autograd.grad(msdc_ext.cost_volume(left, right, 24), (left, right), grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_module_wrapper(device):
    module = msdc_ext.CostVolume(4, mask_left=False)
    left, right = features((1, 2, 3, 5, 4), device)
    assert torch.equal(module(left, right), msdc_ext.cost_volume(left, right, 4, mask_left=False))
    assert "max_disp=4" in repr(module)
    with pytest.raises(ValueError, match="max_disp"):
        msdc_ext.CostVolume(0)


def test_bad_inputs(device):
    left, right = features((2, 3, 4, 5, 3), device)
    with pytest.raises(RuntimeError, match="left must be a 4-D tensor"):
        msdc_ext.cost_volume(left[0], right, 3)
    with pytest.raises(RuntimeError, match="right must be a 4-D tensor"):
        msdc_ext.cost_volume(left, right[0], 3)
    with pytest.raises(RuntimeError, match="same shape"):
        msdc_ext.cost_volume(left, right[:, :2], 3)
    with pytest.raises(RuntimeError, match="same dtype"):
        msdc_ext.cost_volume(left, right.float(), 3)
    with pytest.raises(RuntimeError, match="floating-point"):
        msdc_ext.cost_volume(left.long(), right.long(), 3)
    for bad in (0, -4):
        with pytest.raises(RuntimeError, match="max_disp must be a positive integer"):
            msdc_ext.cost_volume(left, right, bad)
    with pytest.raises(RuntimeError, match="max_disp"):
        msdc_ext.cost_volume(left, right, 2.5)
    with pytest.raises(RuntimeError, match="grad_volume must be a 5-D tensor"):
        torch.ops.msdc_ext._cost_volume_backward(torch.zeros(1, 3, 2, 2, 2, device=device), True)


def test_mismatched_devices_without_a_gpu():
    left = torch.randn(1, 2, 3, 4)
    with pytest.raises(RuntimeError, match="same device, got cpu and meta"):
        msdc_ext.cost_volume(left, left.to("meta"), 2)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_mismatched_devices():
    left = torch.randn(1, 2, 3, 4)
    with pytest.raises(RuntimeError, match="same device"):
        msdc_ext.cost_volume(left, left.cuda(), 2)


@pytest.mark.parametrize("aligned", [True, False])
def test_misaligned_storage_offset(device, aligned):
    left, right = features((2, 3, 4, 16, 6), device, torch.float32)
    if not aligned:
        left, right = misaligned(left), misaligned(right)
        assert left.is_contiguous() and left.data_ptr() % 16 != 0
    left.requires_grad_(True)
    right.requires_grad_(True)
    ours = msdc_ext.cost_volume(left, right, 6)
    assert torch.equal(ours, reference.cost_volume_loop(left, right, 6))
    grad = misaligned(torch.randn_like(ours)) if not aligned else torch.randn_like(ours)
    for got, want in zip(torch.autograd.grad(ours, (left, right), grad),
                         torch.autograd.grad(reference.cost_volume_loop(left, right, 6), (left, right), grad)):
        torch.testing.assert_close(got, want)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
@pytest.mark.parametrize("shape", [(2, 8, 16, 64, 24), (1, 5, 7, 37, 40), (3, 16, 9, 128, 48)])
@pytest.mark.parametrize("mask_left", [True, False])
def test_cpu_cuda_parity(dtype, shape, mask_left):
    left, right = features(shape, "cpu", dtype, requires_grad=True)
    left_cuda = left.detach().cuda().requires_grad_(True)
    right_cuda = right.detach().cuda().requires_grad_(True)
    cpu = msdc_ext.cost_volume(left, right, shape[-1], mask_left=mask_left)
    cuda = msdc_ext.cost_volume(left_cuda, right_cuda, shape[-1], mask_left=mask_left)
    assert torch.equal(cpu, cuda.cpu())
    grad = torch.randn_like(cpu)
    cpu_grads = torch.autograd.grad(cpu, (left, right), grad)
    cuda_grads = torch.autograd.grad(cuda, (left_cuda, right_cuda), grad.cuda())
    for a, b in zip(cpu_grads, cuda_grads):  # same fp32/fp64 accumulation order over d
        torch.testing.assert_close(a, b.cpu(), rtol=1e-6 if dtype == torch.float32 else None,
                                   atol=1e-5 if dtype == torch.float32 else None)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def head(left, right):
        return msdc_ext.cost_volume(left, right, 12).square().mean(dim=1)

    assert_cuda_graphs_match_eager(head, *features((2, 4, 8, 32, 12), "cuda", torch.float32, requires_grad=True))
