"""ONNX export: every op alone, MSDC-Net (compact, and the paper-size network at a small size), and the
PSMNet- and GwcNet-style nets of test_dropin.py export with msdc_ext.onnx's translations, pass
onnx.checker, hold standard operators only, and match PyTorch in onnxruntime on the CPU, at the
traced size and at another one."""
import numpy as np
import onnx
import onnxruntime
import pytest
import torch
from test_dropin import TinyStereoNet

import msdc_ext
import msdc_ext.onnx as msdc_onnx
from msdc_ext import cli
from msdc_ext.inference import BUNDLED_WEIGHTS, load_network


class Unary(torch.nn.Module):
    def __init__(self, op):
        super().__init__()
        self.op = op

    def forward(self, cost):
        return self.op(cost)


class Binary(Unary):
    def forward(self, left, right):
        return self.op(left, right)


def run_onnx(path, inputs):
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {spec.name: tensor.numpy() for spec, tensor in zip(session.get_inputs(), inputs)}
    return torch.from_numpy(session.run(None, feeds)[0])


def assert_matches(path, model, inputs, rtol=1e-4):
    """onnxruntime's output within rtol of PyTorch's, relative to the largest value."""
    got = run_onnx(path, inputs)
    with torch.no_grad():
        want = model(*inputs)
    assert got.shape == want.shape and got.dtype == want.dtype
    assert (got - want).abs().max() <= rtol * want.abs().max()


def assert_standard(proto):
    assert all(node.domain == "" for node in proto.graph.node)
    assert [(opset.domain, opset.version) for opset in proto.opset_import] == [("", msdc_onnx.OPSET)]


FEATURES = ((2, 6, 7, 11), (3, 6, 5, 16))  # the traced size and another: batch, height and width change
COSTS = ((2, 9, 6, 10), (3, 9, 5, 13))
WEIGHT = torch.randn(5, 12, 3, 3, 3)
OPS = {
    "cost_volume": (Binary(lambda l, r: msdc_ext.cost_volume(l, r, 8)), FEATURES),
    "cost_volume, mask_left=False": (Binary(lambda l, r: msdc_ext.cost_volume(l, r, 8, mask_left=False)), FEATURES),
    "cost_volume, D > W": (Binary(lambda l, r: msdc_ext.cost_volume(l, r, 20)), FEATURES),
    "gwc_volume": (Binary(lambda l, r: msdc_ext.gwc_volume(l, r, 8, 3)), FEATURES),
    "correlation_volume": (Binary(lambda l, r: msdc_ext.correlation_volume(l, r, 8)), FEATURES),
    "soft_argmin": (Unary(msdc_ext.soft_argmin), COSTS),
    "soft_argmin, negate=False": (Unary(lambda c: msdc_ext.soft_argmin(c, negate=False)), COSTS),
    "upsample_soft_argmin": (Unary(lambda c: msdc_ext.upsample_soft_argmin(c, 4)), COSTS),
    "upsample_soft_argmin, scale 2, negate=False": (
        Unary(lambda c: msdc_ext.upsample_soft_argmin(c, 2, negate=False)), COSTS),
    "concat_volume_conv3d": (Binary(lambda l, r: msdc_ext.concat_volume_conv3d(l, r, WEIGHT, 8)), FEATURES),
    "concat_volume_conv3d, stride 2, mask_left=False": (
        Binary(lambda l, r: msdc_ext.concat_volume_conv3d(l, r, WEIGHT, 7, stride=2, mask_left=False)), FEATURES),
}


class Lookup(torch.nn.Module):
    def __init__(self, on_the_fly):
        super().__init__()
        self.on_the_fly = on_the_fly

    def forward(self, left, right, disparity):
        if self.on_the_fly:
            return msdc_ext.corr_lookup_on_the_fly(left, msdc_ext.feature_pyramid_1d(right, 4), disparity, 4)
        return msdc_ext.corr_pyramid_lookup(msdc_ext.corr_pyramid_1d(left, right, 4), disparity, 4)


@pytest.mark.parametrize("on_the_fly", [False, True], ids=["stored", "on_the_fly"])
def test_the_lookups_export_with_their_pyramids(tmp_path, on_the_fly):
    """RAFT-Stereo's lookup: positions past the rows read zero and a NaN disparity samples NaN, at any size."""
    def inputs(batch, height, width):
        disparity = torch.rand(batch, 1, height, width) * (width + 12) - 6
        disparity[0, 0, 0, :2] = torch.tensor([float("nan"), 1e9])
        return torch.randn(batch, 8, height, width), torch.randn(batch, 8, height, width), disparity

    model = Lookup(on_the_fly).eval()  # the exporter warns about a module in training mode
    example = inputs(2, 5, 40)
    assert_standard(msdc_ext.onnx.export(model, example, tmp_path / "lookup.onnx"))
    for args in (example, inputs(3, 4, 57), inputs(1, 2, 4)):  # at W = 4 the last level has width 0
        got = run_onnx(tmp_path / "lookup.onnx", args)
        want = model(*args)
        assert torch.equal(got.isnan(), want.isnan()) and got.isnan().any()
        scale = want.nan_to_num().abs().max()
        torch.testing.assert_close(got.nan_to_num(), want.nan_to_num(), rtol=0, atol=1e-4 * scale)


class GeometryLookup(torch.nn.Module):
    """IGEV's combined geometry lookup: 2 levels of geometry and unscaled correlation, radius 4."""

    def forward(self, left, right, volume, disparity):
        lookup = msdc_ext.CombinedGeoEncodingLookup(left, right, volume, num_levels=2, radius=4)
        B, _, H, W = disparity.shape
        coords = torch.arange(W, dtype=disparity.dtype).reshape(1, 1, W, 1).expand(B, H, W, 1)
        return lookup(disparity, coords)


def test_the_geometry_lookup_exports_with_its_pyramids(tmp_path):
    """Disparities past the volume read zero and a NaN disparity samples NaN, at any size and depth."""
    def inputs(batch, height, width, depth):
        disparity = torch.rand(batch, 1, height, width) * (depth + 12) - 6
        disparity[0, 0, 0, :2] = torch.tensor([float("nan"), 1e9])
        return (torch.randn(batch, 8, height, width), torch.randn(batch, 8, height, width),
                torch.randn(batch, 4, depth, height, width), disparity)

    model = GeometryLookup().eval()
    example = inputs(2, 5, 24, 12)
    assert_standard(msdc_ext.onnx.export(model, example, tmp_path / "geometry.onnx"))
    for args in (example, inputs(1, 3, 17, 9), inputs(1, 2, 5, 1)):  # depth 1: level 1 has depth 0
        got = run_onnx(tmp_path / "geometry.onnx", args)
        want = model(*args)
        assert torch.equal(got.isnan(), want.isnan()) and got.isnan().any()
        scale = want.nan_to_num().abs().max()
        torch.testing.assert_close(got.nan_to_num(), want.nan_to_num(), rtol=0, atol=1e-4 * scale)


@pytest.mark.parametrize("name", OPS)
def test_each_op_exports_and_matches_at_any_size(tmp_path, name):
    model, shapes = OPS[name]
    model.eval()
    arity = 2 if isinstance(model, Binary) else 1
    example, other = ([torch.randn(shape) for _ in range(arity)] for shape in shapes)
    proto = msdc_onnx.export(model, tuple(example), tmp_path / "op.onnx")
    assert_standard(proto)
    assert_matches(tmp_path / "op.onnx", model, example)
    assert_matches(tmp_path / "op.onnx", model, other)


def test_the_graph_does_not_grow_with_the_disparities(tmp_path):
    sizes = []
    for max_disp in (4, 48, 192):
        model = Binary(lambda l, r, max_disp=max_disp: msdc_ext.cost_volume(l, r, max_disp)).eval()
        sizes.append(len(msdc_onnx.export(model, (torch.randn(2, 4, 6, 8),) * 2, tmp_path / "cv.onnx").graph.node))
    assert sizes[0] == sizes[1] == sizes[2] <= 20, sizes


def assert_network_exports_and_matches(model, path):
    """Exported at 64x96, the file runs at another batch and size (any multiple of 32) as the network does."""
    generator = torch.Generator().manual_seed(0)
    example = tuple(torch.rand(1, 3, 64, 96, generator=generator) for _ in range(2))
    other = tuple(torch.rand(2, 3, 96, 160, generator=generator) for _ in range(2))
    assert_standard(msdc_onnx.export(model, example, path))
    assert_matches(path, model, example)
    assert_matches(path, model, other)


@pytest.mark.parametrize("weights", ["compact", "paper"])
def test_the_bundled_networks_export_and_match(tmp_path, weights):
    """The paper-size network at a small size: any multiple of 32 runs from the one file."""
    model, _, _ = load_network(BUNDLED_WEIGHTS[weights])
    assert_network_exports_and_matches(model, tmp_path / "net.onnx")


def test_the_cubic_head_exports_and_matches(tmp_path):
    from msdc_ext.models import msdcnet_small

    torch.manual_seed(0)
    assert_network_exports_and_matches(msdcnet_small(recovery="cubic").eval(), tmp_path / "net.onnx")


@pytest.mark.parametrize("volume", ["concat", "gwc"])
def test_the_ported_psmnet_and_gwcnet_nets_still_export(tmp_path, volume):
    torch.manual_seed(0)
    model = TinyStereoNet(volume, fused=True).eval()
    example = tuple(torch.rand(2, 3, 32, 48) for _ in range(2))
    other = tuple(torch.rand(1, 3, 48, 64) for _ in range(2))
    assert_standard(msdc_onnx.export(model, example, tmp_path / "net.onnx", multiple=4))
    assert_matches(tmp_path / "net.onnx", model, example)
    assert_matches(tmp_path / "net.onnx", model, other)


def test_export_refuses_an_example_off_the_size_multiple(tmp_path):
    model, _, _ = load_network(BUNDLED_WEIGHTS["compact"])
    for h, w in ((64, 90), (32, 96)):  # off the multiple, and one multiple, which torch.export would fix
        with pytest.raises(ValueError, match=r"args: the example height and width must be multiples of 32 from 64, "
                                             rf"got \[\(1, 3, {h}, {w}\), \(1, 3, {h}, {w}\)\]"):
            msdc_onnx.export(model, (torch.rand(1, 3, h, w),) * 2, tmp_path / "net.onnx")
    assert not list(tmp_path.iterdir())
    with pytest.raises(TypeError, match="args must be a tuple"):
        msdc_onnx.export(model, torch.rand(1, 3, 64, 96), tmp_path / "net.onnx")


def test_the_export_command(tmp_path, capsys):
    path = tmp_path / "out" / "msdcnet.onnx"
    cli.main(["export", "--onnx", str(path), "--weights", "compact", "--height", "64", "--width", "96"])
    captured = capsys.readouterr()
    assert captured.err.startswith("python -m msdc_ext export: tracing MSDC-Net (model 'compact', max_disp 192) in "
                                   "float32 at 96x64 (WxH)")
    written, checked = captured.out.strip().splitlines()
    assert written.startswith(f"wrote {path}: ") and ", opset 18, float32, " in written
    assert float(checked.split()[-2]) < 1e-2
    proto = onnx.load(str(path))
    assert [i.name for i in proto.graph.input] == ["left", "right"] and proto.graph.output[0].name == "disparity"
    model, _, _ = load_network(BUNDLED_WEIGHTS["compact"])
    assert_matches(path, model, tuple(torch.rand(1, 3, 128, 64) for _ in range(2)))


def test_the_float16_file_keeps_float32_images_and_disparity(tmp_path, capsys):
    path = tmp_path / "half.onnx"
    cli.main(["export", "--onnx", str(path), "--weights", "compact", "--height", "64", "--width", "96", "--fp16"])
    assert ", float16, " in capsys.readouterr().out
    model, _, _ = load_network(BUNDLED_WEIGHTS["compact"])
    images = tuple(torch.rand(1, 3, 64, 128) for _ in range(2))
    got = run_onnx(path, images)
    with torch.no_grad():
        want = model(*images)
    assert got.dtype == torch.float32 and got.shape == want.shape
    assert np.median((got - want).abs().numpy()) < 0.1  # float16 arithmetic, float32 regression
    assert any(init.data_type == onnx.TensorProto.FLOAT16 for init in onnx.load(str(path)).graph.initializer)


def test_export_command_errors(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["export", "--onnx", str(blocker / "net.onnx"), "--weights", "compact"])
    assert exit_info.value.code == 2
    assert capsys.readouterr().err.strip() == \
        f"python -m msdc_ext export: --onnx {blocker}: cannot write a file there (File exists)"
    for bad, message in ((str(tmp_path), f"--onnx {str(tmp_path)!r}: expected the path of a file to write"),
                         ("", "--onnx '': expected the path of a file to write")):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["export", "--onnx", bad, "--weights", "compact"])
        assert exit_info.value.code == 2 and capsys.readouterr().err.strip() == f"python -m msdc_ext export: {message}"
    checkpoint = tmp_path / "weights.pt"
    checkpoint.write_bytes(open(BUNDLED_WEIGHTS["compact"], "rb").read())
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["export", "--onnx", str(checkpoint), "--checkpoint", str(checkpoint)])
    assert exit_info.value.code == 2 and "is the network file it exports; give another path" in capsys.readouterr().err
    assert checkpoint.read_bytes() == open(BUNDLED_WEIGHTS["compact"], "rb").read()
    with pytest.raises(SystemExit) as exit_info:  # the bundled file that --weights names, too
        cli.main(["export", "--onnx", BUNDLED_WEIGHTS["compact"], "--weights", "compact"])
    assert exit_info.value.code == 2 and "is the network file it exports" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["export", "--onnx", str(checkpoint), "--checkpoint", str(tmp_path / "missing.pt")])
    assert capsys.readouterr().err.strip() == \
        f"python -m msdc_ext export: checkpoint '{tmp_path / 'missing.pt'}' does not exist"
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["export", "--onnx", str(tmp_path / "net.onnx"), "--weights", "compact", "--height", "32"])
    assert exit_info.value.code == 2
    assert "argument --height: expected a multiple of 32 from 64, got 32" in capsys.readouterr().err
