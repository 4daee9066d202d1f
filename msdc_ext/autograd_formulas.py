"""Autograd formulas of the msdc_ext ops, first and second order.

Each first-order backward calls its own backward op, so it is itself traceable by torch.compile. Second order
(``create_graph=True``: gradient penalties, gradgradcheck):

- The volumes, the concat conv and the lookups' level gradients are linear in the incoming gradient, and their
  backward ops are linear or bilinear, so each backward op gets a formula of its own, written with the forward op
  and the backward ops: the fast kernels all the way down, to any order.
- Where a gradient is nonlinear in an input (the softmax of the heads; a lookup's interpolation weights in the
  disparity), the first-order backward, when it runs under create_graph, differentiates the op's PyTorch reference
  (msdc_ext/reference.py) instead: exact, at the reference's memory. The lookups' reference there samples by
  gathers (reference.gather_rows), since grid_sample's backward has no derivative on CUDA. The backward ops of
  those gradients refuse to be differentiated themselves, naming the op, so that no autograd fallback ever guesses.
"""
import math

import torch

from . import reference
from .ops import _accumulation_dtype

_ops = torch.ops.msdc_ext


def _register(name, backward, setup_context):
    torch.library.register_autograd(f"msdc_ext::{name}", backward, setup_context=setup_context)


def _zeros_for_none(tensors, likes):
    return [torch.zeros_like(like) if t is None else t for t, like in zip(tensors, likes)]


def _opmath(tensor):
    return tensor.to(_accumulation_dtype(tensor.dtype))


def _reference_gradients(function, inputs, needs, grad):
    """The gradients of function(*inputs) for the inputs that need one, as differentiable tensors (create_graph)."""
    wanted = [t for t, need in zip(inputs, needs) if need]
    with torch.enable_grad():
        out = function(*inputs)
    grads = iter(torch.autograd.grad(out, wanted, grad, create_graph=True, materialize_grads=True))
    return [next(grads) if need else None for need in needs]


def _refuse_second_order(name, forward):
    """A backward op whose gradient is nonlinear in its inputs: differentiating it directly raises."""

    def setup_context(ctx, inputs, output):
        pass

    def backward(ctx, *grads):
        raise RuntimeError(
            f"msdc_ext::{name} is not differentiable. Differentiate msdc_ext.{forward} with create_graph=True "
            f"instead: its second order differentiates the reference formulation")

    _register(name, backward, setup_context)


# cost_volume: the volume is linear in its inputs and its backward is the adjoint, so the backward of the backward is
# the forward again.

def _cost_volume_setup_context(ctx, inputs, keyword_only_inputs, output):
    ctx.mask_left = keyword_only_inputs.get("mask_left", True)


def _cost_volume_backward(ctx, grad_volume):
    need_left, need_right = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    if not (need_left or need_right):
        return None, None, None
    grad_left, grad_right = _ops._cost_volume_backward(grad_volume, ctx.mask_left)
    return grad_left if need_left else None, grad_right if need_right else None, None


_register("cost_volume", _cost_volume_backward, _cost_volume_setup_context)


def _cost_volume_adjoint_setup_context(ctx, inputs, output):
    ctx.max_disp = inputs[0].shape[2]
    ctx.mask_left = inputs[1]


def _cost_volume_adjoint_backward(ctx, grad_grad_left, grad_grad_right):
    if not ctx.needs_input_grad[0] or (grad_grad_left is None and grad_grad_right is None):
        return None, None
    # left and right have one shape: a missing one is zero
    grad_grad_left, grad_grad_right = _zeros_for_none((grad_grad_left, grad_grad_right),
                                                      (grad_grad_right, grad_grad_left))
    return _ops.cost_volume(grad_grad_left, grad_grad_right, ctx.max_disp, mask_left=ctx.mask_left), None


_register("_cost_volume_backward", _cost_volume_adjoint_backward, _cost_volume_adjoint_setup_context)


# gwc_volume: bilinear in (left, right). Its backward (grad_left, grad_right) = B(g, left, right) is linear in g and
# in each view, so with upstream (v_left, v_right):
#   d/dg     = gwc(v_left, right) + gwc(left, v_right)
#   d/dleft  = B(g, left, v_right).left      d/dright = B(g, v_left, right).right

def _gwc_volume_setup_context(ctx, inputs, output):
    ctx.save_for_backward(inputs[0], inputs[1])


def _gwc_volume_backward(ctx, grad_volume):
    need_left, need_right = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    if not (need_left or need_right):
        return None, None, None, None
    left, right = ctx.saved_tensors
    grad_left, grad_right = _ops._gwc_volume_backward(grad_volume, left, right)
    return grad_left if need_left else None, grad_right if need_right else None, None, None


_register("gwc_volume", _gwc_volume_backward, _gwc_volume_setup_context)


def _gwc_volume_adjoint_setup_context(ctx, inputs, output):
    ctx.save_for_backward(*inputs)


def _gwc_volume_adjoint_backward(ctx, v_left, v_right):
    grad, left, right = ctx.saved_tensors
    need_grad, need_left, need_right = ctx.needs_input_grad
    _, groups, max_disp, _, _ = grad.shape
    grad_grad = grad_left = grad_right = None
    if need_grad:
        terms = []
        if v_left is not None:
            terms.append(_ops.gwc_volume(v_left, right, max_disp, groups))
        if v_right is not None:
            terms.append(_ops.gwc_volume(left, v_right, max_disp, groups))
        grad_grad = sum(terms) if terms else torch.zeros_like(grad)
    if need_left and v_right is not None:
        grad_left = _ops._gwc_volume_backward(grad, left, v_right)[0]
    if need_right and v_left is not None:
        grad_right = _ops._gwc_volume_backward(grad, v_left, right)[1]
    return grad_grad, grad_left, grad_right


_register("_gwc_volume_backward", _gwc_volume_adjoint_backward, _gwc_volume_adjoint_setup_context)


# The heads: the softmax makes their gradient nonlinear in the cost.

def _soft_argmin_setup_context(ctx, inputs, keyword_only_inputs, output):
    disparity, logsumexp = output
    ctx.mark_non_differentiable(logsumexp)
    ctx.negate = keyword_only_inputs.get("negate", True)
    ctx.save_for_backward(inputs[0], disparity, logsumexp)


def _soft_argmin_backward(ctx, grad_disparity, _grad_logsumexp):
    if not ctx.needs_input_grad[0]:
        return None
    cost, disparity, logsumexp = ctx.saved_tensors
    if torch.is_grad_enabled():
        return _reference_gradients(lambda c: reference.soft_argmin(_opmath(c), negate=ctx.negate), [cost], [True],
                                    grad_disparity)[0]
    return _ops._soft_argmin_backward(grad_disparity, cost, disparity, logsumexp, ctx.negate)


_register("soft_argmin", _soft_argmin_backward, _soft_argmin_setup_context)
_refuse_second_order("_soft_argmin_backward", "soft_argmin")


def _upsample_soft_argmin_setup_context(ctx, inputs, keyword_only_inputs, output):
    disparity, logsumexp = output
    ctx.mark_non_differentiable(logsumexp)
    ctx.scale = inputs[1] if len(inputs) > 1 else 4
    ctx.negate = keyword_only_inputs.get("negate", True)
    ctx.save_for_backward(inputs[0], disparity, logsumexp)


def _upsample_soft_argmin_backward(ctx, grad_disparity, _grad_logsumexp):
    if not ctx.needs_input_grad[0]:
        return None, None
    cost, disparity, logsumexp = ctx.saved_tensors
    if torch.is_grad_enabled():  # builds the upsampled volume, as the reference does
        head = lambda c: reference.upsample_soft_argmin(_opmath(c), ctx.scale, negate=ctx.negate)  # noqa: E731
        return _reference_gradients(head, [cost], [True], grad_disparity)[0], None
    return _ops._upsample_soft_argmin_backward(
        grad_disparity, cost, disparity, logsumexp, ctx.scale, ctx.negate), None


_register("upsample_soft_argmin", _upsample_soft_argmin_backward, _upsample_soft_argmin_setup_context)
_refuse_second_order("_upsample_soft_argmin_backward", "upsample_soft_argmin")


# concat_volume_conv3d: linear in the views (left, right) together and in the weight. Its backward
# (grad_left, grad_right, grad_weight) = B(g, left, right, weight), so with upstream (v_left, v_right, v_weight):
#   d/dg              = op(v_left, v_right, weight) + op(left, right, v_weight)
#   d/dweight         = B(g, v_left, v_right, weight).weight
#   d/d(left, right)  = B(g, left, right, v_weight).(left, right)

def _concat_volume_conv3d_setup_context(ctx, inputs, keyword_only_inputs, output):
    left, right, weight, ctx.max_disp = inputs
    ctx.stride = keyword_only_inputs.get("stride", 1)
    ctx.mask_left = keyword_only_inputs.get("mask_left", True)
    ctx.save_for_backward(left, right, weight)


def _concat_volume_conv3d_backward(ctx, grad):
    if not any(ctx.needs_input_grad[:3]):
        return None, None, None, None
    left, right, weight = ctx.saved_tensors
    grads = _ops._concat_volume_conv3d_backward(grad, left, right, weight, ctx.max_disp, ctx.stride, ctx.mask_left)
    return (*(g if need else None for g, need in zip(grads, ctx.needs_input_grad[:3])), None)


_register("concat_volume_conv3d", _concat_volume_conv3d_backward, _concat_volume_conv3d_setup_context)


def _concat_volume_conv3d_adjoint_setup_context(ctx, inputs, output):
    grad, left, right, weight, ctx.max_disp, ctx.stride, ctx.mask_left = inputs
    ctx.save_for_backward(grad, left, right, weight)


def _concat_volume_conv3d_adjoint_backward(ctx, v_left, v_right, v_weight):
    grad, left, right, weight = ctx.saved_tensors
    need_grad, need_left, need_right, need_weight = ctx.needs_input_grad[:4]
    arguments = (ctx.max_disp, ctx.stride, ctx.mask_left)
    views_given = v_left is not None or v_right is not None
    if views_given:
        v_left, v_right = _zeros_for_none((v_left, v_right), (left, right))
    grad_grad = grad_left = grad_right = grad_weight = None
    if need_grad:
        terms = []
        if views_given:
            terms.append(_ops.concat_volume_conv3d(v_left, v_right, weight, ctx.max_disp, stride=ctx.stride,
                                                   mask_left=ctx.mask_left))
        if v_weight is not None:
            terms.append(_ops.concat_volume_conv3d(left, right, v_weight, ctx.max_disp, stride=ctx.stride,
                                                   mask_left=ctx.mask_left))
        grad_grad = sum(terms) if terms else torch.zeros_like(grad)
    if need_weight and views_given:
        grad_weight = _ops._concat_volume_conv3d_backward(grad, v_left, v_right, weight, *arguments)[2]
    if (need_left or need_right) and v_weight is not None:
        grad_left, grad_right, _ = _ops._concat_volume_conv3d_backward(grad, left, right, v_weight, *arguments)
    return (grad_grad, grad_left if need_left else None, grad_right if need_right else None, grad_weight,
            None, None, None)


_register("_concat_volume_conv3d_backward", _concat_volume_conv3d_adjoint_backward,
          _concat_volume_conv3d_adjoint_setup_context)


# The lookups: linear in the levels, whose gradient op L(g, disparity) is linear in g. So with upstream v (one per
# level): d/dg = lookup(v, disparity), d/ddisparity = the lookup's disparity gradient of g at v. The disparity's own
# gradient is nonlinear in the disparity (the interpolation weights): under create_graph it comes from the reference.

def _corr_pyramid_lookup_setup_context(ctx, inputs, output):
    pyramid, disparity, ctx.radius = inputs
    ctx.widths = [level.shape[-1] for level in pyramid]
    ctx.save_for_backward(disparity, *pyramid)


def _corr_pyramid_lookup_backward(ctx, grad):
    need_levels, need_disparity = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
    disparity, *pyramid = ctx.saved_tensors
    if need_disparity and torch.is_grad_enabled():
        grad_disparity, *grad_pyramid = _reference_gradients(
            lambda d, *levels: reference.corr_pyramid_lookup(levels, d, ctx.radius, reference.gather_rows),
            [disparity, *pyramid],
            [True, *need_levels], grad)
        return grad_pyramid, grad_disparity, None
    grad_pyramid = [None] * len(pyramid)
    if any(need_levels):  # a level that needs no gradient gets width 0: nothing is computed for it
        widths = [width if need else 0 for width, need in zip(ctx.widths, need_levels)]
        grads = _ops._corr_pyramid_lookup_backward(grad, disparity, widths, ctx.radius)
        grad_pyramid = [g if need else None for g, need in zip(grads, need_levels)]
    grad_disparity = _ops._corr_pyramid_lookup_disparity_backward(grad, pyramid, disparity, ctx.radius) \
        if need_disparity else None
    return grad_pyramid, grad_disparity, None


_register("corr_pyramid_lookup", _corr_pyramid_lookup_backward, _corr_pyramid_lookup_setup_context)


def _corr_level_gradients_setup_context(ctx, inputs, output):
    grad, disparity, ctx.widths, ctx.radius = inputs
    ctx.save_for_backward(grad, disparity)


def _corr_level_gradients_backward(ctx, v_levels):  # one gradient per output level, as a list
    grad, disparity = ctx.saved_tensors
    need_grad, need_disparity = ctx.needs_input_grad[:2]
    B, _, H, W1 = disparity.shape
    v_levels = [torch.zeros(B, H, W1, width, dtype=grad.dtype, device=grad.device) if v is None else v
                for v, width in zip(v_levels, ctx.widths)]
    grad_grad = _ops.corr_pyramid_lookup(v_levels, disparity, ctx.radius) if need_grad else None
    grad_disparity = _ops._corr_pyramid_lookup_disparity_backward(grad, v_levels, disparity, ctx.radius) \
        if need_disparity else None
    return grad_grad, grad_disparity, None, None


_register("_corr_pyramid_lookup_backward", _corr_level_gradients_backward, _corr_level_gradients_setup_context)
_refuse_second_order("_corr_pyramid_lookup_disparity_backward", "corr_pyramid_lookup")


def _corr_lookup_on_the_fly_setup_context(ctx, inputs, output):
    left, right_pyramid, disparity, ctx.radius = inputs
    ctx.save_for_backward(left, disparity, *right_pyramid)


def _corr_lookup_on_the_fly_backward(ctx, grad):
    need_left, need_levels, need_disparity = ctx.needs_input_grad[:3]
    left, disparity, *right_pyramid = ctx.saved_tensors
    if need_disparity and torch.is_grad_enabled():
        grads = _reference_gradients(
            lambda l, d, *levels: reference.corr_lookup_on_the_fly(l, levels, d, ctx.radius, reference.gather_rows),
            [left, disparity, *right_pyramid], [need_left, True, *need_levels], grad)
        return grads[0], grads[2:], grads[1], None
    B, C, H, W1 = left.shape
    scale = 1 / math.sqrt(C)
    grad_left = torch.zeros_like(left) if need_left else None
    grad_levels = [torch.zeros_like(right) if need else None for right, need in zip(right_pyramid, need_levels)]
    # bands of rows whose widest level gradient [B, rows, W1, W_l] holds at most a quarter of left's elements
    # (or one row)
    widest = max(right.shape[-1] for right in right_pyramid)
    rows = max(1, min(H, (B * C * H * W1 // 4) // max(1, B * W1 * widest)))
    for top in range(0, H, rows):
        band = slice(top, min(H, top + rows))
        band_grad, band_disparity, band_left = grad[:, :, band], disparity[:, :, band], left[:, :, band]
        for l, right in enumerate(right_pyramid):
            if not (need_left or need_levels[l]):
                continue
            widths = [right.shape[-1] if i == l else 0 for i in range(len(right_pyramid))]
            level_grad = _ops._corr_pyramid_lookup_backward(band_grad, band_disparity, widths, ctx.radius)[l]
            if need_left:
                grad_left[:, :, band] += torch.einsum("bhxu,bchu->bchx", level_grad, right[:, :, band]) * scale
            if need_levels[l]:
                grad_levels[l][:, :, band] += torch.einsum("bhxu,bchx->bchu", level_grad, band_left) * scale
    grad_disparity = _ops._corr_lookup_on_the_fly_disparity_backward(
        grad, left, right_pyramid, disparity, ctx.radius) if need_disparity else None
    return grad_left, grad_levels, grad_disparity, None


_register("corr_lookup_on_the_fly", _corr_lookup_on_the_fly_backward, _corr_lookup_on_the_fly_setup_context)
_refuse_second_order("_corr_lookup_on_the_fly_disparity_backward", "corr_lookup_on_the_fly")


def _volume_disparity_gradients(grad, pyramid, disparity, radius, corr_pyramid, corr_disparity, need_disparity,
                                need_corr_disparity):
    """(grad_disparity, grad_corr_disparity) of the volume lookup, each None unless needed."""
    if not (need_disparity or need_corr_disparity):
        return None, None
    grads = _ops._volume_pyramid_lookup_disparity_backward(grad, pyramid, disparity, radius, corr_pyramid,
                                                           corr_disparity)
    return grads[0] if need_disparity else None, grads[1] if need_corr_disparity else None


def _volume_pyramid_lookup_setup_context(ctx, inputs, output):
    pyramid, disparity, ctx.radius, corr_pyramid, corr_disparity = inputs
    ctx.levels, ctx.corr = len(pyramid), len(corr_pyramid) > 0
    ctx.depths = [level.shape[2] for level in pyramid]
    ctx.corr_widths = [level.shape[-1] for level in corr_pyramid]
    ctx.save_for_backward(disparity, corr_disparity, *pyramid, *corr_pyramid)


def _volume_pyramid_lookup_backward(ctx, grad):
    need_levels, need_disparity, _, need_corr_levels, need_corr_disparity = ctx.needs_input_grad
    disparity, corr_disparity, *levels = ctx.saved_tensors
    pyramid, corr_pyramid = levels[:ctx.levels], levels[ctx.levels:]
    need_corr_levels = need_corr_levels if ctx.corr else []
    need_corr_disparity = bool(need_corr_disparity) and ctx.corr
    if (need_disparity or need_corr_disparity) and torch.is_grad_enabled():
        def lookup(d, d_corr, *all_levels):
            return reference.volume_pyramid_lookup(all_levels[:ctx.levels], d, ctx.radius, all_levels[ctx.levels:],
                                                   d_corr, reference.gather_rows)

        grads = _reference_gradients(
            lookup, [disparity, corr_disparity, *pyramid, *corr_pyramid],
            [need_disparity, need_corr_disparity, *need_levels, *need_corr_levels], grad)
        return grads[2:2 + ctx.levels], grads[0], None, grads[2 + ctx.levels:], grads[1]
    grad_pyramid, grad_corr_pyramid = [None] * ctx.levels, [None] * len(corr_pyramid)
    if any(need_levels) or any(need_corr_levels):  # depth or width 0: nothing is computed for a level
        depths = [depth if need else 0 for depth, need in zip(ctx.depths, need_levels)]
        corr_widths = [width if need else 0 for width, need in zip(ctx.corr_widths, need_corr_levels)]
        grads = _ops._volume_pyramid_lookup_backward(grad, disparity, corr_disparity, depths, corr_widths, ctx.radius)
        grad_pyramid = [g if need else None for g, need in zip(grads[:ctx.levels], need_levels)]
        grad_corr_pyramid = [g if need else None for g, need in zip(grads[ctx.levels:], need_corr_levels)]
    grad_disparity, grad_corr_disparity = _volume_disparity_gradients(
        grad, pyramid, disparity, ctx.radius, corr_pyramid, corr_disparity, need_disparity, need_corr_disparity)
    return grad_pyramid, grad_disparity, None, grad_corr_pyramid, grad_corr_disparity


_register("volume_pyramid_lookup", _volume_pyramid_lookup_backward, _volume_pyramid_lookup_setup_context)


def _volume_level_gradients_setup_context(ctx, inputs, output):
    grad, disparity, corr_disparity, ctx.depths, ctx.corr_widths, ctx.radius = inputs
    ctx.save_for_backward(grad, disparity, corr_disparity)


def _volume_level_gradients_backward(ctx, v_levels):
    grad, disparity, corr_disparity = ctx.saved_tensors
    need_grad, need_disparity, need_corr_disparity = ctx.needs_input_grad[:3]
    B, _, H, W = disparity.shape
    levels = len(ctx.depths)
    C = grad.shape[1] // levels // (2 * ctx.radius + 1) - (1 if ctx.corr_widths else 0)
    shapes = [(B, C, depth, H, W) for depth in ctx.depths] + [(B, H, W, width) for width in ctx.corr_widths]
    v_levels = [torch.zeros(shape, dtype=grad.dtype, device=grad.device) if v is None else v
                for v, shape in zip(v_levels, shapes)]
    v_pyramid, v_corr = v_levels[:levels], v_levels[levels:]
    grad_grad = _ops.volume_pyramid_lookup(v_pyramid, disparity, ctx.radius, v_corr, corr_disparity) \
        if need_grad else None
    grad_disparity, grad_corr_disparity = _volume_disparity_gradients(
        grad, v_pyramid, disparity, ctx.radius, v_corr, corr_disparity, need_disparity, need_corr_disparity)
    return grad_grad, grad_disparity, grad_corr_disparity, None, None, None


_register("_volume_pyramid_lookup_backward", _volume_level_gradients_backward, _volume_level_gradients_setup_context)
_refuse_second_order("_volume_pyramid_lookup_disparity_backward", "volume_pyramid_lookup")
