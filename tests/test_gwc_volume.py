"""gwc_volume and correlation_volume on the CPU, and on CUDA where a GPU is present."""
import pytest
import torch
from conftest import assert_cuda_graphs_match_eager, misaligned

import msdc_ext
from msdc_ext import reference

# (B, C, H, W, D, G), edge shapes included: D > W, D = 1, W = 1, G = 1, G = C.
SHAPES = [(2, 8, 5, 7, 4, 4), (1, 6, 3, 4, 9, 3), (3, 4, 2, 6, 1, 2), (1, 4, 3, 1, 3, 1), (2, 5, 4, 9, 5, 5),
          (1, 16, 6, 20, 12, 8)]


def features(B, C, H, W, device, dtype=torch.float64):
    return (torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=True),
            torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=True))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_matches_gwcnet_loop(device, shape, dtype):
    B, C, H, W, D, G = shape
    left, right = features(B, C, H, W, device, dtype)
    ours = msdc_ext.gwc_volume(left, right, D, G)
    want = reference.gwc_volume_loop(left, right, D, G)
    assert ours.shape == (B, G, D, H, W)
    torch.testing.assert_close(ours, want)
    grad = torch.randn_like(ours)
    for got, expected in zip(torch.autograd.grad(ours, (left, right), grad),
                             torch.autograd.grad(want, (left, right), grad)):
        torch.testing.assert_close(got, expected)


def test_correlation_is_one_group(device):
    left, right = features(2, 6, 4, 9, device)
    corr = msdc_ext.correlation_volume(left, right, 5)
    assert corr.shape == (2, 5, 4, 9)
    torch.testing.assert_close(corr, reference.correlation_volume_loop(left, right, 5))
    # d = 1, w = 3: the channel mean of left[..., 3] * right[..., 2]
    torch.testing.assert_close(corr[:, 1, :, 3], (left[..., 3] * right[..., 2]).mean(1))


def test_non_contiguous_and_channels_last(device):
    left = torch.randn(2, 8, 10, 6, device=device, dtype=torch.float64).transpose(2, 3).requires_grad_()
    right = torch.randn(2, 8, 6, 10, device=device, dtype=torch.float64).to(
        memory_format=torch.channels_last).requires_grad_()
    ours = msdc_ext.gwc_volume(left, right, 4, 2)
    want = reference.gwc_volume_loop(left, right, 4, 2)
    torch.testing.assert_close(ours, want)
    grad = torch.randn_like(ours)
    for got, expected in zip(torch.autograd.grad(ours, (left, right), grad),
                             torch.autograd.grad(want, (left, right), grad)):
        torch.testing.assert_close(got, expected)


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_reduced_precision_within_twice_pytorch(device, dtype):
    left, right = features(2, 16, 5, 12, device, torch.float64)
    truth = reference.gwc_volume_loop(left, right, 6, 4)
    ours = msdc_ext.gwc_volume(left.to(dtype), right.to(dtype), 6, 4)
    pytorch = reference.gwc_volume_loop(left.to(dtype), right.to(dtype), 6, 4)
    assert ours.dtype == dtype
    assert (ours.double() - truth).abs().max() <= 2 * (pytorch.double() - truth).abs().max() + 1e-6


def test_empty_and_gradcheck(device):
    left, right = features(0, 4, 3, 5, device)
    assert msdc_ext.gwc_volume(left, right, 3, 2).shape == (0, 2, 3, 3, 5)
    left, right = features(1, 4, 2, 5, device)
    assert torch.autograd.gradcheck(lambda l, r: msdc_ext.gwc_volume(l, r, 6, 2), (left, right))


def test_opcheck_compile_and_determinism(device):
    left, right = features(2, 8, 4, 6, device, torch.float32)
    torch.library.opcheck(torch.ops.msdc_ext.gwc_volume.default, (left, right, 5, 4))
    compiled = torch.compile(lambda l, r: msdc_ext.gwc_volume(l, r, 5, 4).mean(1), fullgraph=True)
    torch.testing.assert_close(compiled(left, right), msdc_ext.gwc_volume(left, right, 5, 4).mean(1))
    grad = torch.randn(2, 4, 5, 4, 6, device=device)
    first = torch.autograd.grad(msdc_ext.gwc_volume(left, right, 5, 4), (left, right), grad)
    second = torch.autograd.grad(msdc_ext.gwc_volume(left, right, 5, 4), (left, right), grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_module_and_bad_inputs(device):
    left, right = features(1, 6, 3, 4, device)
    assert torch.equal(msdc_ext.GwcVolume(3, 2)(left, right), msdc_ext.gwc_volume(left, right, 3, 2))
    with pytest.raises(ValueError, match="groups"):
        msdc_ext.GwcVolume(3, 0)
    with pytest.raises(RuntimeError, match="groups must divide the channels"):
        msdc_ext.gwc_volume(left, right, 3, 4)
    with pytest.raises(RuntimeError, match="groups must be a positive integer"):
        msdc_ext.gwc_volume(left, right, 3, 0)
    with pytest.raises(RuntimeError, match="max_disp must be a positive integer"):
        msdc_ext.gwc_volume(left, right, 0, 2)
    with pytest.raises(RuntimeError, match="same shape"):
        msdc_ext.gwc_volume(left, right[:, :, :2], 3, 2)
    with pytest.raises(RuntimeError, match="floating-point"):
        msdc_ext.gwc_volume(left.long(), right.long(), 3, 2)


@pytest.mark.parametrize("aligned", [True, False])
def test_misaligned_storage_offset(device, aligned):
    left, right = (torch.randn(2, 8, 3, 16, device=device) for _ in range(2))
    if not aligned:  # the kernels' scalar path
        left, right = misaligned(left), misaligned(right)
        assert left.data_ptr() % 16 != 0
    left.requires_grad_(True)
    right.requires_grad_(True)
    ours = msdc_ext.gwc_volume(left, right, 7, 2)
    want = reference.gwc_volume_loop(left, right, 7, 2)
    torch.testing.assert_close(ours, want)
    grad = torch.randn_like(ours)
    grad = grad if aligned else misaligned(grad)
    for got, expected in zip(torch.autograd.grad(ours, (left, right), grad),
                             torch.autograd.grad(want, (left, right), grad)):
        torch.testing.assert_close(got, expected)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.float16, torch.bfloat16])
# Rows of up to 128 columns take the one-warp-per-row backward: odd widths, D > W, a partial
# channel chunk (9 channels) and max_disp 1,700 included. Then rows of several column tiles,
# channel chunks and disparity blocks (the staged backward), and a max_disp whose staged tile
# does not fit in shared memory (the unstaged one).
@pytest.mark.parametrize("shape", [(2, 40, 8, 64, 24, 10), (1, 12, 5, 37, 40, 3), (2, 320, 4, 128, 48, 40),
                                   (1, 9, 3, 32, 12, 1), (1, 4, 2, 16, 1700, 2), (1, 16, 2, 300, 70, 1),
                                   (1, 4, 2, 132, 1100, 2)])
def test_cpu_cuda_parity(dtype, shape):
    B, C, H, W, D, G = shape
    left, right = (torch.randn(B, C, H, W, dtype=torch.float64).to(dtype) for _ in range(2))
    grad = torch.randn(B, G, D, H, W, dtype=torch.float64).to(dtype)
    results = []
    for dev in ("cpu", "cuda"):
        l, r = left.to(dev).requires_grad_(), right.to(dev).requires_grad_()
        out = msdc_ext.gwc_volume(l, r, D, G)
        results.append([out, *torch.autograd.grad(out, (l, r), grad.to(dev))])
    tolerance = {torch.float16: 2e-3, torch.bfloat16: 2e-2}.get(dtype)
    for cpu, cuda in zip(*results):
        # low precision: both accumulate in fp32 but may round the last step differently
        torch.testing.assert_close(cuda.cpu(), cpu, rtol=tolerance, atol=tolerance)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def head(left, right):  # the GwcNet volume and the correlation (G = 1) volume in one graph
        return (msdc_ext.gwc_volume(left, right, 12, 4).square().mean(dim=(1, 2)) +
                msdc_ext.correlation_volume(left, right, 12).tanh().mean(dim=1))

    assert_cuda_graphs_match_eager(head, *features(2, 16, 8, 32, "cuda", torch.float32))
