"""The fake kernels check what the real kernels check, with the same messages: every bad input below fails alike in
eager mode, under FakeTensorMode and while torch.compile(fullgraph=True) traces (so that a trace never succeeds
only to fail at run time). Shapes stay symbolic where they should: one graph serves many widths."""
import pytest
import torch
from torch._subclasses.fake_tensor import FakeTensorMode

import msdc_ext  # noqa: F401  (registers the ops)

ops = torch.ops.msdc_ext


def bad_inputs(device):
    """name -> (op, args) for inputs the kernels reject."""
    def t(*shape, dtype=torch.float32, on=device):
        return torch.randn(*shape, dtype=dtype, device=on) if dtype.is_floating_point else \
            torch.zeros(*shape, dtype=dtype, device=on)

    left, weight = t(1, 2, 3, 4), t(3, 4, 3, 3, 3)
    cost = t(1, 5, 2, 3)
    stat = t(1, 2, 3)
    pyramid = [t(1, 2, 4, 6), t(1, 2, 4, 3)]
    d = t(1, 1, 2, 4)
    lookup_grad = t(1, 6, 2, 4)
    geometry = [t(1, 2, 6, 2, 4), t(1, 2, 3, 2, 4)]
    corr = [t(1, 2, 4, 4), t(1, 2, 4, 2)]
    volume_grad = t(1, 2 * 3 * 3, 2, 4)
    cases = {
        "cost_volume: left 3-D": (ops.cost_volume, (left[0], left, 4)),
        "cost_volume: right 3-D": (ops.cost_volume, (left, left[0], 4)),
        "cost_volume: shapes": (ops.cost_volume, (left, left[..., :3], 4)),
        "cost_volume: dtypes": (ops.cost_volume, (left, left.double(), 4)),
        "cost_volume: integer": (ops.cost_volume, (left.long(), left.long(), 4)),
        "cost_volume: max_disp": (ops.cost_volume, (left, left, 0)),
        "_cost_volume_backward: odd channels": (ops._cost_volume_backward, (t(1, 3, 4, 3, 4), True)),
        "_cost_volume_backward: integer": (ops._cost_volume_backward, (t(1, 4, 4, 3, 4, dtype=torch.int32), True)),
        "gwc_volume: groups 0": (ops.gwc_volume, (left, left, 4, 0)),
        "gwc_volume: groups must divide": (ops.gwc_volume, (left, left, 4, 3)),
        "_gwc_volume_backward: shape": (ops._gwc_volume_backward, (t(1, 3, 4, 3, 4), left, left)),
        "_gwc_volume_backward: dtype": (ops._gwc_volume_backward, (t(1, 2, 4, 3, 4).double(), left, left)),
        "soft_argmin: 3-D": (ops.soft_argmin, (cost[0],)),
        "soft_argmin: no disparity": (ops.soft_argmin, (cost[:, :0],)),
        "soft_argmin: integer": (ops.soft_argmin, (cost.long(),)),
        "_soft_argmin_backward: shape": (ops._soft_argmin_backward, (stat[..., :2], cost, stat, stat, True)),
        "_soft_argmin_backward: dtype": (ops._soft_argmin_backward, (stat, cost, stat.double(), stat, True)),
        "upsample_soft_argmin: scale": (ops.upsample_soft_argmin, (cost, 0)),
        "_upsample_soft_argmin_backward: shape": (
            ops._upsample_soft_argmin_backward, (stat, cost, stat, stat, 2, True)),
        "concat_volume_conv3d: weight 4-D": (ops.concat_volume_conv3d, (left, left, weight[0], 4)),
        "concat_volume_conv3d: weight channels": (ops.concat_volume_conv3d, (left, left, weight[:, :3], 4)),
        "concat_volume_conv3d: weight dtype": (ops.concat_volume_conv3d, (left, left, weight.double(), 4)),
        "concat_volume_conv3d: stride 0": (ops.concat_volume_conv3d, (left, left, weight, 4), {"stride": 0}),
        "concat_volume_conv3d: stride 2^32": (ops.concat_volume_conv3d, (left, left, weight, 4), {"stride": 2**32}),
        "concat_volume_conv3d: no channels": (ops.concat_volume_conv3d, (left, left, weight[:0], 4)),
        "concat_volume_conv3d: no rows": (ops.concat_volume_conv3d, (left[:, :, :0], left[:, :, :0], weight, 4)),
        "_concat_volume_conv3d_backward: shape": (
            ops._concat_volume_conv3d_backward, (t(1, 3, 4, 3, 3), left, left, weight, 4, 1, True)),
        "_concat_volume_conv3d_backward: dtype": (
            ops._concat_volume_conv3d_backward, (t(1, 3, 4, 3, 4).double(), left, left, weight, 4, 1, True)),
        "corr_pyramid_lookup: no levels": (ops.corr_pyramid_lookup, ([], d, 1)),
        "corr_pyramid_lookup: 9 levels": (ops.corr_pyramid_lookup, (pyramid[:1] * 9, d, 1)),
        "corr_pyramid_lookup: radius": (ops.corr_pyramid_lookup, (pyramid, d, 65)),
        "corr_pyramid_lookup: level 0 3-D": (ops.corr_pyramid_lookup, ([pyramid[0][0]], d, 1)),
        "corr_pyramid_lookup: level 1 3-D": (ops.corr_pyramid_lookup, ([pyramid[0], pyramid[1][0]], d, 1)),
        "corr_pyramid_lookup: level 1 rows": (ops.corr_pyramid_lookup, ([pyramid[0], pyramid[1][:, :1]], d, 1)),
        "corr_pyramid_lookup: level dtypes": (ops.corr_pyramid_lookup, ([pyramid[0], pyramid[1].double()], d, 1)),
        "corr_pyramid_lookup: integer levels": (ops.corr_pyramid_lookup, ([pyramid[0].long()], d, 1)),
        "corr_pyramid_lookup: disparity shape": (ops.corr_pyramid_lookup, (pyramid, d[..., :3], 1)),
        "corr_pyramid_lookup: float16 disparity": (ops.corr_pyramid_lookup, (pyramid, d.half(), 1)),
        "_corr_pyramid_lookup_backward: widths": (ops._corr_pyramid_lookup_backward, (lookup_grad, d, [6, -1], 1)),
        "_corr_pyramid_lookup_backward: disparity 3-D": (
            ops._corr_pyramid_lookup_backward, (lookup_grad, d[0], [6, 3], 1)),
        "_corr_pyramid_lookup_backward: grad shape": (
            ops._corr_pyramid_lookup_backward, (lookup_grad[:, :5], d, [6, 3], 1)),
        "_corr_pyramid_lookup_backward: disparity dtype": (
            ops._corr_pyramid_lookup_backward, (lookup_grad, d.double(), [6, 3], 1)),
        "_corr_pyramid_lookup_disparity_backward: grad dtype": (
            ops._corr_pyramid_lookup_disparity_backward, (lookup_grad.double(), pyramid, d, 1)),
        "corr_lookup_on_the_fly: left 3-D": (ops.corr_lookup_on_the_fly, (left[0], [left], d, 1)),
        "corr_lookup_on_the_fly: integer left": (ops.corr_lookup_on_the_fly, (left.long(), [left], d, 1)),
        "corr_lookup_on_the_fly: no channels": (ops.corr_lookup_on_the_fly, (left[:, :0], [left[:, :0]], d, 1)),
        "corr_lookup_on_the_fly: level channels": (ops.corr_lookup_on_the_fly, (left, [left[:, :1]], d, 1)),
        "corr_lookup_on_the_fly: batch": (
            ops.corr_lookup_on_the_fly, (left, [torch.cat([left, left])], d, 1)),
        "corr_lookup_on_the_fly: dtype": (ops.corr_lookup_on_the_fly, (left, [left.double()], d, 1)),
        "_corr_lookup_on_the_fly_disparity_backward: grad dtype": (
            ops._corr_lookup_on_the_fly_disparity_backward, (t(1, 3, 2, 4).double(), left[:, :, :2], [left[:, :, :2]],
                                                              d, 1)),
        "volume_pyramid_lookup: no levels": (ops.volume_pyramid_lookup, ([], d, 1, [], None)),
        "volume_pyramid_lookup: level 0 4-D": (ops.volume_pyramid_lookup, ([geometry[0][0]], d, 1, [], None)),
        "volume_pyramid_lookup: level 1 channels": (
            ops.volume_pyramid_lookup, ([geometry[0], geometry[1][:, :1]], d, 1, [], None)),
        "volume_pyramid_lookup: level dtypes": (
            ops.volume_pyramid_lookup, ([geometry[0], geometry[1].double()], d, 1, [], None)),
        "volume_pyramid_lookup: corr levels": (ops.volume_pyramid_lookup, (geometry, d, 1, corr[:1], d)),
        "volume_pyramid_lookup: corr shape": (
            ops.volume_pyramid_lookup, (geometry, d, 1, [corr[0], corr[1][:, :1]], d)),
        "volume_pyramid_lookup: corr dtype": (
            ops.volume_pyramid_lookup, (geometry, d, 1, [level.double() for level in corr], d)),
        "volume_pyramid_lookup: no corr_disparity": (ops.volume_pyramid_lookup, (geometry, d, 1, corr, None)),
        "volume_pyramid_lookup: stray corr_disparity": (ops.volume_pyramid_lookup, (geometry, d, 1, [], d)),
        "volume_pyramid_lookup: corr_disparity dtype": (
            ops.volume_pyramid_lookup, (geometry, d, 1, corr, d.half())),
        "volume_pyramid_lookup: disparity shape": (ops.volume_pyramid_lookup, (geometry, d[..., :3], 1, [], None)),
        "_volume_pyramid_lookup_backward: corr widths": (
            ops._volume_pyramid_lookup_backward, (volume_grad, d, d, [6, 3], [4], 1)),
        "_volume_pyramid_lookup_backward: depths": (
            ops._volume_pyramid_lookup_backward, (volume_grad, d, d, [6, -3], [4, 2], 1)),
        "_volume_pyramid_lookup_backward: grad channels": (
            ops._volume_pyramid_lookup_backward, (volume_grad[:, :17], d, d, [6, 3], [4, 2], 1)),
        "_volume_pyramid_lookup_backward: grad 3-D": (
            ops._volume_pyramid_lookup_backward, (volume_grad[0], d, d, [6, 3], [4, 2], 1)),
        "_volume_pyramid_lookup_disparity_backward: grad dtype": (
            ops._volume_pyramid_lookup_disparity_backward, (volume_grad.double(), geometry, d, 1, corr, d)),
    }
    return cases


CASES = list(bad_inputs(torch.device("cpu")))


def wrong_device_inputs():
    """name -> (op, args) with one tensor on the CPU and the others on CUDA: the message names that tensor."""
    cuda, cpu = torch.device("cuda"), torch.device("cpu")
    left, weight = torch.randn(1, 2, 3, 4, device=cuda), torch.randn(3, 4, 3, 3, 3, device=cuda)
    pyramid, d = [torch.randn(1, 2, 4, 6, device=cuda)], torch.randn(1, 1, 2, 4, device=cuda)
    geometry, corr = [torch.randn(1, 2, 6, 2, 4, device=cuda)], [torch.randn(1, 2, 4, 4, device=cuda)]
    return {
        "concat_volume_conv3d: weight on another device": (
            ops.concat_volume_conv3d, (left.to(cpu), left.to(cpu), weight, 4)),
        "cost_volume: right on another device": (ops.cost_volume, (left, left.to(cpu), 4)),
        "corr_pyramid_lookup: disparity on another device": (ops.corr_pyramid_lookup, (pyramid, d.to(cpu), 1)),
        "volume_pyramid_lookup: corr on another device": (
            ops.volume_pyramid_lookup, (geometry, d, 1, [level.to(cpu) for level in corr], d)),
    }


def fake_message(op, args, kwargs):
    with FakeTensorMode(allow_non_fake_inputs=False) as mode:
        fakes = torch.utils._pytree.tree_map_only(torch.Tensor, mode.from_tensor, args)
        with pytest.raises(RuntimeError) as raised:
            op(*fakes, **kwargs)
    return str(raised.value)


def eager_message(op, args, kwargs):
    with pytest.raises(RuntimeError) as raised:
        op(*args, **kwargs)
    return str(raised.value)


@pytest.mark.parametrize("name", CASES)
def test_the_fake_kernel_raises_the_real_kernels_message(device, name):
    op, args, *kwargs = bad_inputs(device)[name]
    kwargs = kwargs[0] if kwargs else {}
    assert fake_message(op, args, kwargs) == eager_message(op, args, kwargs)


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("name, named", [
    ("concat_volume_conv3d: weight on another device", "weight must have the features' dtype and device"),
    ("cost_volume: right on another device", "left and right must be on the same device"),
    ("corr_pyramid_lookup: disparity on another device", "disparity must be on cuda:0, got cpu"),
    ("volume_pyramid_lookup: corr on another device", "corr_pyramid must have pyramid's dtype and device")])
def test_a_tensor_on_another_device_is_named_alike(name, named):
    op, args = wrong_device_inputs()[name]
    message = eager_message(op, args, {})
    assert named in message and fake_message(op, args, {}) == message


@pytest.mark.parametrize("name", [name for name in CASES if not name.startswith("_")])
def test_torch_compile_fails_while_tracing_with_the_same_message(device, name):
    op, args, *kwargs = bad_inputs(device)[name]
    kwargs = kwargs[0] if kwargs else {}
    message = eager_message(op, args, kwargs)
    compiled_graphs = []

    def backend(graph, example_inputs):
        compiled_graphs.append(graph)
        return graph.forward

    torch._dynamo.reset()
    compiled = torch.compile(lambda *a: op(*a, **kwargs), fullgraph=True, backend=backend)
    with pytest.raises(Exception) as raised:
        compiled(*args)
    assert message in str(raised.value)
    assert not compiled_graphs  # it failed in the fake kernel, not later in the real one


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_a_stride_past_int_is_refused_on_cuda_before_any_narrowing():
    # float64: no TF32 in either conv
    left = torch.randn(1, 2, 3, 4, device="cuda", dtype=torch.float64)
    weight = torch.randn(3, 4, 3, 3, 3, device="cuda", dtype=torch.float64)
    with pytest.raises(RuntimeError, match=r"stride must be an integer in \[1, 2\^31 - 1\], got 4294967296"):
        msdc_ext.concat_volume_conv3d(left, left, weight, 4, stride=2**32)
    out = msdc_ext.concat_volume_conv3d(left, left, weight, 4, stride=1000)  # past every size: one output each
    torch.testing.assert_close(out, torch.nn.functional.conv3d(msdc_ext.cost_volume(left, left, 4), weight,
                                                               stride=1000, padding=1))


def test_the_lookups_compile_one_graph_for_many_widths(device):
    """widths and depths are SymInt[]: torch.compile(dynamic=True) traces the forward and backward once for three
    row widths and volume depths (of one parity: pooling drops an odd last column, and guards on it)."""
    from torch._dynamo.testing import CompileCounterWithBackend

    def lookups(left, right, geometry, disparity):
        stored = msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(left, right, 2), disparity, 2)
        on_the_fly = msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, 2), disparity, 2)
        volume = msdc_ext.volume_pyramid_lookup(msdc_ext.volume_pyramid_1d(geometry, 2), disparity, 2)
        return stored.sum() + on_the_fly.sum() + volume.sum()

    counter = CompileCounterWithBackend("aot_eager")
    torch._dynamo.reset()
    compiled = torch.compile(lookups, backend=counter, dynamic=True, fullgraph=True)
    for width in (12, 16, 22):
        left, right = (torch.randn(2, 4, 3, width, device=device, requires_grad=True) for _ in "lr")
        geometry = torch.randn(2, 2, width - 2, 3, width, device=device, requires_grad=True)
        disparity = torch.rand(2, 1, 3, width, device=device) * width / 2
        inputs = (left, right, geometry)
        grads = torch.autograd.grad(compiled(*inputs, disparity), inputs)
        want = torch.autograd.grad(lookups(*inputs, disparity), inputs)
        for got, expected in zip(grads, want):
            torch.testing.assert_close(got, expected)
    assert counter.frame_count == 1
