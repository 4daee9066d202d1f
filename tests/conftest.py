import pytest
import torch

import msdc_ext  # noqa: F401  (registers the ops)

_cuda = pytest.param(
    "cuda", marks=[pytest.mark.cuda, pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")])


@pytest.fixture(params=["cpu", _cuda])
def device(request):
    """Every op test runs on the CPU, and on CUDA where a GPU is present."""
    return torch.device(request.param)


@pytest.fixture(autouse=True)
def _seed():
    torch.manual_seed(0)


def misaligned(tensor):
    """The same values, contiguous but starting one element past a 16-byte boundary, so the
    kernels must take their scalar (unpacked) path."""
    storage = torch.empty(tensor.numel() + 1, dtype=tensor.dtype, device=tensor.device)
    view = storage[1:].view(tensor.shape)
    view.copy_(tensor)
    return view


def assert_cuda_graphs_match_eager(head, *inputs):
    """torch.compile(mode="reduce-overhead") records head's forward and backward as CUDA graphs;
    the replayed outputs and input gradients must equal eager's."""
    compiled = torch.compile(head, mode="reduce-overhead", fullgraph=True)
    for _ in range(3):  # warm-up, record, replay
        out = compiled(*inputs)
        grads = torch.autograd.grad(out.sum(), inputs)
    eager = head(*inputs)
    torch.testing.assert_close(out, eager)
    for got, want in zip(grads, torch.autograd.grad(eager.sum(), inputs)):
        torch.testing.assert_close(got, want)
