import pytest
import torch
import torch.nn.functional as F
from conftest import assert_cuda_graphs_match_eager

import msdc_ext
from msdc_ext import reference

# (B, C, H, W, F, D, stride), edge shapes included: D > W, D = 1, W = 1, H = 1, B = 1, strides 2 and 3, and
# rows wider than a CUDA block's 128 columns with D over several of the stride-1 kernels' 16-disparity stages.
SHAPES = [
    (2, 3, 5, 7, 4, 6, 1),
    (1, 4, 6, 9, 3, 9, 1),
    (2, 2, 3, 4, 2, 11, 1),  # D > W
    (3, 1, 2, 5, 2, 1, 1),  # D = 1
    (1, 2, 4, 1, 3, 3, 1),  # W = 1
    (1, 1, 1, 1, 1, 1, 1),
    (2, 5, 1, 16, 2, 5, 1),  # H = 1
    (1, 3, 8, 12, 4, 8, 2),
    (2, 2, 7, 10, 3, 9, 2),  # odd sizes, stride 2
    (1, 2, 6, 11, 2, 7, 3),
    (1, 2, 3, 300, 2, 40, 1),  # three column tiles, three stages
    (1, 1, 2, 140, 1, 150, 1),  # D > W over two column tiles
    (1, 1, 2, 129, 1, 16, 1),  # the last column alone in its tile; D one whole stage
    (1, 1, 2, 129, 1, 17, 1),  # and one disparity into the next stage
]


def inputs(shape, device, dtype=torch.float64, requires_grad=False):
    B, C, H, W, Fo, _, _ = shape
    left = torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=requires_grad)
    right = torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=requires_grad)
    weight = torch.randn(Fo, 2 * C, 3, 3, 3, device=device, dtype=dtype, requires_grad=requires_grad)
    return left, right, weight


def both(shape, mask_left, *tensors):
    D, stride = shape[-2:]
    return (msdc_ext.concat_volume_conv3d(*tensors, D, stride=stride, mask_left=mask_left),
            reference.concat_volume_conv3d(*tensors, D, stride=stride, mask_left=mask_left))


@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("mask_left", [True, False])
def test_float64_matches_the_volume_then_conv3d(device, shape, mask_left):
    tensors = inputs(shape, device, requires_grad=True)
    ours, want = both(shape, mask_left, *tensors)
    B, _, H, W, Fo, D, s = shape
    assert ours.shape == want.shape == (B, Fo, (D - 1) // s + 1, (H - 1) // s + 1, (W - 1) // s + 1)
    torch.testing.assert_close(ours, want, rtol=0, atol=1e-10)
    grad = torch.randn_like(ours)
    for got, expected in zip(torch.autograd.grad(ours, tensors, grad), torch.autograd.grad(want, tensors, grad)):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)


def test_float32_matches(device):
    shape = (2, 8, 12, 40, 16, 24, 1)
    tensors = inputs(shape, device, torch.float32, requires_grad=True)
    with torch.backends.cudnn.flags(allow_tf32=False):
        ours, want = both(shape, True, *tensors)
        grad = torch.randn_like(ours)
        pairs = zip(torch.autograd.grad(ours, tensors, grad), torch.autograd.grad(want, tensors, grad))
        torch.testing.assert_close(ours, want, rtol=1e-4, atol=1e-4)
        for got, expected in pairs:
            torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-3)


def test_the_mask_and_the_disparity_padding(device):
    """A weight with one tap at a time picks one shifted plane of the volume: the op must zero what the
    volume holds as zero (x < d, and d outside [0, D))."""
    left, right = torch.randn(1, 1, 3, 6, device=device), torch.randn(1, 1, 3, 6, device=device)
    for tap in range(54):
        weight = torch.zeros(1, 2 * 27, device=device)
        weight[0, tap] = 1
        weight = weight.view(1, 2, 3, 3, 3)
        for mask_left in (True, False):
            ours, want = both((1, 1, 3, 6, 1, 5, 1), mask_left, left, right, weight)
            torch.testing.assert_close(ours, want, rtol=0, atol=1e-6)


@pytest.mark.parametrize("stride", [1, 2])
def test_gradcheck(device, stride):
    left, right, weight = inputs((1, 2, 4, 6, 2, 5, stride), device, requires_grad=True)
    for mask_left in (True, False):
        def op(l, r, w, mask_left=mask_left):
            return msdc_ext.concat_volume_conv3d(l, r, w, 5, stride=stride, mask_left=mask_left)

        assert torch.autograd.gradcheck(op, (left, right, weight))


@pytest.mark.parametrize("wanted", [(0,), (1,), (2,), (0, 2)])
def test_only_requested_gradients_are_computed_and_right(device, wanted):
    tensors = inputs((1, 2, 3, 4, 2, 3, 1), device)
    for i in wanted:
        tensors[i].requires_grad_(True)
    grads = torch.autograd.grad(msdc_ext.concat_volume_conv3d(*tensors, 3).sum(), [tensors[i] for i in wanted])
    exact = [t.detach().clone().requires_grad_(True) for t in tensors]
    want = torch.autograd.grad(reference.concat_volume_conv3d(*exact, 3).sum(), [exact[i] for i in wanted])
    for got, expected in zip(grads, want):
        torch.testing.assert_close(got, expected, rtol=0, atol=1e-10)


@pytest.mark.parametrize("mask_left", [True, False])
def test_opcheck(device, mask_left):
    left, right, weight = inputs((2, 3, 4, 6, 2, 5, 1), device, torch.float32, requires_grad=True)
    torch.library.opcheck(torch.ops.msdc_ext.concat_volume_conv3d.default, (left, right, weight, 5),
                          {"stride": 1, "mask_left": mask_left})
    grad = torch.randn(2, 2, 5, 4, 6, device=device)
    torch.library.opcheck(torch.ops.msdc_ext._concat_volume_conv3d_backward.default,
                          (grad, left.detach(), right.detach(), weight.detach(), 5, 1, mask_left))


def test_torch_compile_fullgraph_matches_eager(device):
    def stem(left, right, weight):
        return msdc_ext.concat_volume_conv3d(left * 2, right, weight, 6).relu().mean(dim=1)

    tensors = inputs((2, 3, 5, 8, 4, 6, 1), device, torch.float32, requires_grad=True)
    compiled = torch.compile(stem, fullgraph=True)
    eager_out, compiled_out = stem(*tensors), compiled(*tensors)
    torch.testing.assert_close(compiled_out, eager_out)
    grad = torch.randn_like(eager_out)
    pairs = zip(torch.autograd.grad(compiled_out, tensors, grad), torch.autograd.grad(eager_out, tensors, grad))
    for got, want in pairs:
        torch.testing.assert_close(got, want)


def test_backward_is_bitwise_deterministic(device):
    """Our gathers are, and the products' gradients are cuBLAS's on CUDA, which repeat on one card and stream."""
    tensors = inputs((2, 4, 8, 24, 8, 12, 1), device, torch.float32, requires_grad=True)
    grad = torch.randn(2, 8, 12, 8, 24, device=device)
    first = torch.autograd.grad(msdc_ext.concat_volume_conv3d(*tensors, 12), tensors, grad)
    second = torch.autograd.grad(msdc_ext.concat_volume_conv3d(*tensors, 12), tensors, grad)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_non_contiguous_and_empty_inputs(device):
    left = torch.randn(2, 3, 10, 6, device=device, dtype=torch.float64).transpose(2, 3)
    right = torch.randn(2, 5, 6, 10, device=device, dtype=torch.float64)[:, 1:4]
    weight = torch.randn(4, 6, 3, 3, 3, device=device, dtype=torch.float64).transpose(2, 4)
    ours, want = both((2, 3, 6, 10, 4, 7, 1), True, left, right, weight)
    torch.testing.assert_close(ours, want, rtol=0, atol=1e-10)
    empty = inputs((0, 3, 4, 5, 2, 3, 1), device, requires_grad=True)
    out = msdc_ext.concat_volume_conv3d(*empty, 3)
    assert out.shape == (0, 2, 3, 4, 5)
    grads = torch.autograd.grad(out.sum(), empty)
    assert [g.shape for g in grads] == [t.shape for t in empty] and all(not g.any() for g in grads)


def test_bad_inputs(device):
    left, right, weight = inputs((1, 2, 3, 4, 3, 5, 1), device)
    with pytest.raises(RuntimeError, match=r"weight must be \[F, 2C, 3, 3, 3\] with 2C = 4"):
        msdc_ext.concat_volume_conv3d(left, right, weight[:, :3], 5)
    with pytest.raises(RuntimeError, match="weight must be a 5-D tensor"):
        msdc_ext.concat_volume_conv3d(left, right, weight[0], 5)
    with pytest.raises(RuntimeError, match="weight must have the features' dtype"):
        msdc_ext.concat_volume_conv3d(left, right, weight.float(), 5)
    for stride in (0, 2**31, 2**32):  # checked before the CUDA kernels narrow it to int
        with pytest.raises(RuntimeError, match=rf"stride must be an integer in \[1, 2\^31 - 1\], got {stride}"):
            msdc_ext.concat_volume_conv3d(left, right, weight, 5, stride=stride)
    with pytest.raises(RuntimeError, match="max_disp must be a positive integer"):
        msdc_ext.concat_volume_conv3d(left, right, weight, 0)
    with pytest.raises(RuntimeError, match="same shape"):
        msdc_ext.concat_volume_conv3d(left, right[:, :, :2], weight, 5)
    with pytest.raises(TypeError, match="weight must be a Tensor, got None"):
        msdc_ext.concat_volume_conv3d(left, right, None, 5)
    with pytest.raises(TypeError, match="stride must be an int"):
        msdc_ext.concat_volume_conv3d(left, right, weight, 5, stride=True)


def test_autocast_runs_in_the_lower_precision_like_conv3d():
    left, right, weight = inputs((1, 2, 4, 6, 3, 5, 1), "cpu", torch.float32)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = msdc_ext.concat_volume_conv3d(left, right, weight, 5)
        want = F.conv3d(msdc_ext.cost_volume(left, right, 5), weight, padding=1)
    assert out.dtype == want.dtype == torch.bfloat16
    exact = reference.concat_volume_conv3d(*(t.bfloat16().double() for t in (left, right, weight)), 5)
    torch.testing.assert_close(out.double(), exact, rtol=2**-7, atol=1e-2)  # bf16 inputs, float32 sums


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("dtype", [torch.float32, torch.float16, torch.bfloat16])
@pytest.mark.parametrize(
    "shape", [(2, 16, 16, 64, 16, 24, 1), (1, 8, 9, 37, 8, 40, 1), (1, 8, 4, 200, 8, 40, 1), (2, 8, 12, 48, 16, 24, 2)])
@pytest.mark.parametrize("mask_left", [True, False])
def test_cuda_error_within_twice_pytorchs(dtype, shape, mask_left):
    """As flash-attention tests: against a float64 reference, our error in `dtype` is at most twice
    PyTorch's own (cost_volume + conv3d in `dtype`), forward and backward."""
    tensors64 = inputs(shape, "cuda", torch.float64, requires_grad=True)
    tensors = [t.detach().to(dtype).requires_grad_(True) for t in tensors64]
    exact_inputs = [t.detach().double().requires_grad_(True) for t in tensors]
    with torch.backends.cudnn.flags(allow_tf32=False):
        ours, theirs = both(shape, mask_left, *tensors)
        exact = reference.concat_volume_conv3d(*exact_inputs, shape[-2], stride=shape[-1], mask_left=mask_left)
        grad = torch.randn_like(exact)
        ours_grads = torch.autograd.grad(ours, tensors, grad.to(dtype))
        theirs_grads = torch.autograd.grad(theirs, tensors, grad.to(dtype))
        exact_grads = torch.autograd.grad(exact, exact_inputs, grad)

    def error(a, b):
        return (a.double() - b).abs().max().item()

    def slack(want):  # in float32 both errors are a few ulps of summation order: allow 8 of the largest value's
        return 8 * 2**-24 * want.abs().max().item() if dtype == torch.float32 else 1e-6

    assert error(ours, exact) <= 2 * error(theirs, exact) + slack(exact)
    for got, pytorch, want in zip(ours_grads, theirs_grads, exact_grads):
        assert error(got, want) <= 2 * error(pytorch, want) + slack(want)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cpu_cuda_parity_float64():
    shape = (2, 6, 10, 33, 5, 19, 1)
    tensors = inputs(shape, "cpu", requires_grad=True)
    tensors_cuda = [t.detach().cuda().requires_grad_(True) for t in tensors]
    cpu = msdc_ext.concat_volume_conv3d(*tensors, 19)
    cuda = msdc_ext.concat_volume_conv3d(*tensors_cuda, 19)
    torch.testing.assert_close(cpu, cuda.cpu(), rtol=0, atol=1e-10)
    grad = torch.randn_like(cpu)
    for a, b in zip(torch.autograd.grad(cpu, tensors, grad), torch.autograd.grad(cuda, tensors_cuda, grad.cuda())):
        torch.testing.assert_close(a, b.cpu(), rtol=0, atol=1e-10)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_graphs_reduce_overhead_match_eager():
    def stem(left, right, weight):
        return msdc_ext.concat_volume_conv3d(left, right, weight, 12).square().mean(dim=1)

    assert_cuda_graphs_match_eager(stem, *inputs((2, 4, 8, 32, 4, 12, 1), "cuda", torch.float32, requires_grad=True))
