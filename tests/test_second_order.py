"""Second-order gradients (create_graph=True: gradient penalties, gradgradcheck) through every op: exact, or refused
with an error that names the op. No op may fall through to PyTorch's autograd fallback, which warns "an autograd
kernel was not registered" and then gives wrong numbers."""
import warnings

import pytest
import torch
import torch.nn.functional as F

import msdc_ext
from msdc_ext import reference


def randn(*shape, device, requires_grad=True):
    return torch.randn(*shape, device=device, dtype=torch.float64, requires_grad=requires_grad)


def off_integers(d, levels=3):
    """Disparities no level sees near an integer, where the interpolation has no derivative."""
    for level in range(levels):
        scaled = d / 2**level
        d = torch.where((scaled - scaled.round()).abs() < 1e-2, d + 0.25 * 2**level, d)
    return d


def disparity(*shape, extent, device):
    return off_integers(torch.rand(*shape, device=device, dtype=torch.float64) * (extent + 4) - 2).requires_grad_()


def cases(device):
    """name -> (function, inputs): every op, with every input that takes a gradient."""
    left, right = randn(1, 4, 3, 7, device=device), randn(1, 4, 3, 7, device=device)
    weight = randn(3, 8, 3, 3, 3, device=device)
    cost = randn(2, 5, 3, 4, device=device)
    d_rows = disparity(1, 1, 3, 7, extent=7, device=device)
    geometry = randn(1, 2, 6, 3, 7, device=device)
    d_volume = disparity(1, 1, 3, 7, extent=6, device=device)

    def volume_lookup(geometry, d, left, right, d_corr):
        return msdc_ext.volume_pyramid_lookup(msdc_ext.volume_pyramid_1d(geometry, 2), d, 1,
                                              corr_pyramid=msdc_ext.corr_pyramid_1d(left, right, 2, scaled=False),
                                              corr_disparity=d_corr)

    return {
        "cost_volume": (lambda l, r: msdc_ext.cost_volume(l, r, 5), (left, right)),
        "cost_volume, mask_left=False": (lambda l, r: msdc_ext.cost_volume(l, r, 9, mask_left=False), (left, right)),
        "gwc_volume": (lambda l, r: msdc_ext.gwc_volume(l, r, 5, 2), (left, right)),
        "correlation_volume": (lambda l, r: msdc_ext.correlation_volume(l, r, 4), (left, right)),
        "soft_argmin": (msdc_ext.soft_argmin, (cost,)),
        "soft_argmin, negate=False": (lambda c: msdc_ext.soft_argmin(c, negate=False), (cost,)),
        "upsample_soft_argmin": (lambda c: msdc_ext.upsample_soft_argmin(c, 2), (cost,)),
        "concat_volume_conv3d": (lambda l, r, w: msdc_ext.concat_volume_conv3d(l, r, w, 5), (left, right, weight)),
        "concat_volume_conv3d, stride 2, mask_left=False": (
            lambda l, r, w: msdc_ext.concat_volume_conv3d(l, r, w, 6, stride=2, mask_left=False),
            (left, right, weight)),
        "corr_pyramid_lookup, levels": (
            lambda l, r: msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(l, r, 3), d_rows.detach(), 2),
            (left, right)),
        "corr_pyramid_lookup, with the disparity": (
            lambda l, r, d: msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(l, r, 2), d, 1),
            (left, right, d_rows)),
        "corr_lookup_on_the_fly, features": (
            lambda l, r: msdc_ext.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, 3), d_rows.detach(), 2),
            (left, right)),
        "corr_lookup_on_the_fly, with the disparity": (
            lambda l, r, d: msdc_ext.corr_lookup_on_the_fly(l, msdc_ext.feature_pyramid_1d(r, 2), d, 1),
            (left, right, d_rows)),
        "volume_pyramid_lookup, levels": (
            lambda g, l, r: volume_lookup(g, d_volume.detach(), l, r, d_rows.detach()), (geometry, left, right)),
        "volume_pyramid_lookup, with both disparities": (volume_lookup, (geometry, d_volume, left, right, d_rows)),
    }


CASES = list(cases("cpu"))


@pytest.mark.parametrize("name", CASES)
def test_gradgradcheck(device, name):
    function, inputs = cases(device)[name]
    # the second order of upsample_soft_argmin differentiates trilinear interpolation's backward, whose CUDA kernel
    # adds with atomics (PyTorch lists it as nondeterministic): float64 sums in another order
    nondet_tol = 1e-10 if device.type == "cuda" and name == "upsample_soft_argmin" else 0.0
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        assert torch.autograd.gradgradcheck(function, inputs, nondet_tol=nondet_tol)
    fallbacks = [str(w.message) for w in caught if "autograd kernel was not registered" in str(w.message)]
    assert not fallbacks, fallbacks


def test_the_gathers_sample_as_grid_sample(device):
    """reference.gather_rows, which the lookups' second order differentiates, against grid_sample: inside the
    signals, half a tap and far past their ends, NaN, and signals of width 1 and 0."""
    for width in (7, 1, 0):
        rows = torch.randn(40, 3, width, device=device, dtype=torch.float64)
        positions = torch.rand(40, 9, device=device, dtype=torch.float64) * (width + 10) - 5
        positions[0, :5] = torch.tensor([float("nan"), 1e30, -1e30, -0.5, width - 0.5])
        want, got = reference.grid_sample_rows(rows, positions), reference.gather_rows(rows, positions)
        assert torch.equal(got.isnan(), want.isnan())
        torch.testing.assert_close(got.nan_to_num(), want.nan_to_num(), rtol=0, atol=1e-12)


def test_gradient_penalty_through_concat_volume_conv3d_matches_conv3d(device):
    """d ||dL/dleft||^2 / d weight, the quantity a gradient penalty trains on, against conv3d over the volume."""
    left, right, weight = randn(1, 3, 4, 9, device=device), randn(1, 3, 4, 9, device=device), \
        randn(4, 6, 3, 3, 3, device=device)
    target = torch.randn(1, 4, 6, 4, 9, device=device, dtype=torch.float64)

    def penalty_gradient(op):
        loss = (op(left, right, weight, 6) * target).sum()
        (grad_left,) = torch.autograd.grad(loss, left, create_graph=True)
        return torch.autograd.grad(grad_left.square().sum(), weight)

    want = penalty_gradient(lambda l, r, w, d: F.conv3d(reference.cost_volume(l, r, d), w, padding=1))
    got = penalty_gradient(msdc_ext.concat_volume_conv3d)
    for g, w in zip(got, want):
        torch.testing.assert_close(g, w, rtol=1e-10, atol=1e-10)


def test_gradient_penalty_through_the_heads_matches_the_reference(device):
    cost = randn(2, 6, 3, 5, device=device)
    for op, ref in ((msdc_ext.soft_argmin, reference.soft_argmin),
                    (lambda c: msdc_ext.upsample_soft_argmin(c, 2), lambda c: reference.upsample_soft_argmin(c, 2))):
        results = []
        for head in (op, ref):
            (grad,) = torch.autograd.grad(head(cost).square().sum(), cost, create_graph=True)
            results.append(torch.autograd.grad(grad.square().sum(), cost)[0])
        torch.testing.assert_close(results[0], results[1], rtol=1e-10, atol=1e-10)


def test_the_nonlinear_backward_ops_refuse_to_be_differentiated(device):
    """Their gradients are nonlinear in their inputs: differentiating them directly raises, naming the op (the
    ops' own second order differentiates the reference instead)."""
    ops = torch.ops.msdc_ext
    cost = randn(1, 4, 2, 3, device=device)
    disparity_, logsumexp = (t.detach() for t in ops.soft_argmin(cost))
    grad_pixels = randn(1, 2, 3, device=device)
    small = randn(1, 4, 1, 2, device=device)
    up_disparity, up_logsumexp = (t.detach() for t in ops.upsample_soft_argmin(small, 2))
    levels = [randn(1, 2, 3, 5, device=device), randn(1, 2, 3, 2, device=device)]
    left, d = randn(1, 4, 2, 3, device=device), disparity(1, 1, 2, 3, extent=5, device=device)
    geometry = [randn(1, 2, 5, 2, 3, device=device)]
    calls = {
        "_soft_argmin_backward": lambda: ops._soft_argmin_backward(grad_pixels, cost, disparity_, logsumexp, True),
        "_upsample_soft_argmin_backward": lambda: ops._upsample_soft_argmin_backward(
            randn(1, 2, 4, device=device), small, up_disparity, up_logsumexp, 2, True),
        "_corr_pyramid_lookup_disparity_backward": lambda: ops._corr_pyramid_lookup_disparity_backward(
            randn(1, 6, 2, 3, device=device), levels, d, 1),
        "_corr_lookup_on_the_fly_disparity_backward": lambda: ops._corr_lookup_on_the_fly_disparity_backward(
            randn(1, 3, 2, 3, device=device), left, [randn(1, 4, 2, 6, device=device)], d, 1),
        "_volume_pyramid_lookup_disparity_backward": lambda: ops._volume_pyramid_lookup_disparity_backward(
            randn(1, 6, 2, 3, device=device), geometry, d, 1, [], None)[0],
    }
    for name, call in calls.items():
        out = call()
        with pytest.raises(RuntimeError, match=rf"msdc_ext::{name} is not differentiable"):
            out.sum().backward()
