"""MSDC-Net: the paper's layer and parameter counts, ext vs reference ops, padding, the loss."""
import pytest
import torch

import msdc_ext
from msdc_ext.inference import predict_disparity
from msdc_ext.losses import msdc_smooth_l1
from msdc_ext.models import (
    RECOVERIES,
    MSDCNet,
    count_parameters,
    crop_to,
    cubic_upsample_soft_argmin,
    cubic_upsampling_matrix,
    msdcnet_compact,
    msdcnet_small,
    pad_to_multiple,
)


def test_paper_configuration_counts():
    model = MSDCNet()
    conv2d = [m for m in model.features.modules() if isinstance(m, torch.nn.Conv2d)]
    conv3d = [m for m in model.matching.modules() if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d))]
    assert len(conv2d) == 68 and len(conv3d) == 29  # Table 1: 2D layers 1-68, 3D layers 69-97
    assert abs(count_parameters(model) - 4.6e6) <= 0.1 * 4.6e6
    # every 2D conv is followed by BN (paper 2.1)
    batch_norms = [m for m in model.features.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    assert len(batch_norms) == 68


def assert_ext_and_reference_agree(model):
    """The float64 model's output and every gradient are the same on the fused ops and on the references."""
    model = model.double()
    left, right = torch.rand(2, 3, 64, 96, dtype=torch.float64), torch.rand(2, 3, 64, 96, dtype=torch.float64)
    results = []
    for ops in ("ext", "reference"):
        model.ops = ops
        model.zero_grad()
        disparity = model(left, right)
        assert disparity.shape == (2, 64, 96)
        disparity.square().mean().backward()
        results.append((disparity.detach(), [p.grad.clone() for p in model.parameters()]))
    (ours, our_grads), (theirs, their_grads) = results
    torch.testing.assert_close(ours, theirs, rtol=1e-9, atol=1e-9)
    for a, b in zip(our_grads, their_grads):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("recovery", RECOVERIES)
def test_ext_and_reference_ops_agree(recovery):
    assert_ext_and_reference_agree(msdcnet_small(recovery=recovery))


def test_the_cubic_head_keeps_a_quadratic_costs_minimum_where_the_trilinear_head_pulls_it():
    """On a cost a (k - k0)^2 over 48 quarter-resolution bins whose minimum lies at d on the heads' shared grid
    (bin k at d = 4k + 1.5), past the range's first 8 px: the paper's trilinear head is off by a 4-px-periodic
    error that grows with the sharpness a, the cubic head by at most 0.03 px at any a."""
    k = torch.arange(48, dtype=torch.float64)
    matrix = cubic_upsampling_matrix(48, 4, torch.float64)
    torch.testing.assert_close(matrix.sum(1), torch.ones(192, dtype=torch.float64))
    grid = (torch.arange(192, dtype=torch.float64) + 0.5) / 4 - 0.5
    torch.testing.assert_close((matrix @ (k - 20.3).square())[8:-8], (grid - 20.3).square()[8:-8])
    disparities = [9 + 0.25 * i for i in range(33)]  # two periods of the trilinear head's error

    def errors(head, a):
        costs = torch.stack([a * (k - (d - 1.5) / 4).square() for d in disparities]).view(-1, 48, 1, 1)
        return (head(costs.expand(-1, 48, 2, 2).contiguous()).mean((1, 2)) - torch.tensor(disparities)).abs()

    def cubic(cost):
        return cubic_upsample_soft_argmin(cost, 4, msdc_ext.soft_argmin)

    def trilinear(cost):
        return msdc_ext.upsample_soft_argmin(cost, 4)

    for a in (2, 8, 32):
        assert errors(cubic, a).max() < 0.03
    assert errors(trilinear, 8).max() > 0.25 and errors(trilinear, 32).max() > 0.8


def test_the_cubic_head_computes_in_float32_under_autocast_and_for_bfloat16_costs():
    cost = 4 * torch.rand(2, 12, 4, 6)
    want = cubic_upsample_soft_argmin(cost, 4, msdc_ext.soft_argmin)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        under_autocast = cubic_upsample_soft_argmin(cost, 4, msdc_ext.soft_argmin)
    assert under_autocast.dtype == torch.float32
    torch.testing.assert_close(under_autocast, want)
    rounded = cost.bfloat16()
    torch.testing.assert_close(cubic_upsample_soft_argmin(rounded, 4, msdc_ext.soft_argmin),
                               cubic_upsample_soft_argmin(rounded.float(), 4, msdc_ext.soft_argmin))


def test_the_trilinear_and_cubic_heads_share_their_weights():
    trilinear, cubic = msdcnet_small(), msdcnet_small(recovery="cubic")
    cubic.load_state_dict(trilinear.state_dict())
    assert cubic.state_dict().keys() == trilinear.state_dict().keys()  # its matrix is no weight
    torch.testing.assert_close(cubic.cubic_matrix, cubic_upsampling_matrix(8, 4), rtol=0, atol=0)  # 32 px / 4
    left, right = torch.rand(1, 3, 64, 96), torch.rand(1, 3, 64, 96)
    a, b = predict_disparity(trilinear.eval(), left, right), predict_disparity(cubic.eval(), left, right)
    assert a.shape == b.shape and (a - b).abs().mean() < 1.0  # the same network up to its head


def test_output_range_and_any_size_by_padding():
    model = msdcnet_small().eval()
    left, right = torch.rand(1, 3, 50, 77), torch.rand(1, 3, 50, 77)
    disparity = predict_disparity(model, left, right)
    assert disparity.shape == (1, 50, 77)
    assert (disparity >= 0).all() and (disparity <= model.max_disp - 1).all()
    padded, size = pad_to_multiple(left)
    assert padded.shape[-2:] == (64, 96) and torch.equal(padded[..., -50:, :77], left)
    assert crop_to(torch.zeros(1, 64, 96), size).shape == (1, 50, 77)


def test_bad_inputs():
    model = msdcnet_small()
    with pytest.raises(ValueError, match="multiples of 32"):
        model(torch.rand(1, 3, 50, 64), torch.rand(1, 3, 50, 64))
    with pytest.raises(ValueError, match="left and right"):
        model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 96))
    with pytest.raises(ValueError, match="max_disp"):
        MSDCNet(max_disp=100)
    with pytest.raises(ValueError, match="recovery"):
        MSDCNet(recovery="nearest")
    with pytest.raises(ValueError, match="ops"):
        MSDCNet(ops="cuda")
    with pytest.raises(TypeError, match="left and right must be floating-point images in \\[0, 1\\], got torch.uint8"):
        model(torch.zeros(1, 3, 64, 64, dtype=torch.uint8), torch.zeros(1, 3, 64, 64, dtype=torch.uint8))


@pytest.mark.parametrize("size, message", [
    (dict(width=0), "width must be an int >= 1, got 0"),
    (dict(fusion_channels=-8), "fusion_channels must be an int >= 1, got -8"),
    (dict(dense_layers=0), "dense_layers must be an int >= 1, got 0"),
    (dict(unit_layers=0), "unit_layers must be an int >= 1, got 0"),
    (dict(base_3d=16.0), "base_3d must be an int >= 1, got 16.0"),
    (dict(single_2d_blocks=-1), "single_2d_blocks must be an int >= 0, got -1"),
    (dict(single_3d_width=True), "single_3d_width must be an int >= 1, got True"),
    (dict(blocks_3d=(3, 1)), r"blocks_3d must be 3 ints >= 0, .* got \(3, 1\)"),
    (dict(blocks_3d=(3, -1, 1)), r"blocks_3d must be 3 ints >= 0, .* got \(3, -1, 1\)"),
    (dict(up_blocks_3d=(1, 1, 1, 1)), r"up_blocks_3d must be 0 to 3 ints >= 0, .* got \(1, 1, 1, 1\)"),
    (dict(up_blocks_3d=3), "up_blocks_3d must be 0 to 3 ints >= 0, .* got 3"),
])
def test_structure_sizes_are_checked_when_built(size, message):
    with pytest.raises(ValueError, match=message):
        MSDCNet(**size)


def test_every_decoder_level_can_take_blocks():
    model = msdcnet_small(up_blocks_3d=(1, 0, 2), blocks_3d=(0, 1, 0)).eval()
    with torch.no_grad():
        assert model(torch.rand(1, 3, 64, 64), torch.rand(1, 3, 64, 64)).shape == (1, 64, 64)


def test_loss_matches_the_paper():
    gt = torch.tensor([[10.0, 10.0, 10.0, 0.0, 200.0]])
    pred = torch.tensor([[11.5, 3.0, 13.0, 5.0, 5.0]], requires_grad=True)
    loss = msdc_smooth_l1(pred, gt, max_disp=192)
    # labelled: the first three (0 and >= 192 are not); 1.5^2/3, |7|, and 3 at the critical point
    torch.testing.assert_close(loss, torch.tensor((0.75 + 7.0 + 3.0) / 3))
    loss.backward()
    assert pred.grad[0, 3:].abs().sum() == 0
    valid = torch.tensor([[1.0, 0.0, 0.0, 1.0, 1.0]])
    torch.testing.assert_close(msdc_smooth_l1(pred, gt, 192, valid), torch.tensor(0.75))
    nothing = msdc_smooth_l1(pred, torch.zeros_like(gt), 192)
    assert nothing.item() == 0 and nothing.requires_grad
    with pytest.raises(ValueError, match="same shape"):
        msdc_smooth_l1(pred, gt[:, :2], 192)


@pytest.mark.parametrize("ops", ["ext", "reference"])
def test_fused_stem_is_the_same_network(ops):
    torch.manual_seed(0)
    plain = msdcnet_small(ops=ops).double()
    fused = msdcnet_small(ops=ops, fused_stem=True).double()
    fused.load_state_dict(plain.state_dict())  # the same modules: checkpoints load either way
    left, right = torch.rand(2, 3, 64, 96, dtype=torch.float64), torch.rand(2, 3, 64, 96, dtype=torch.float64)
    outputs = []
    for model in (plain, fused):
        disparity = model(left, right)
        disparity.square().mean().backward()
        outputs.append((disparity.detach(), [p.grad for p in model.parameters()]))
    torch.testing.assert_close(outputs[1][0], outputs[0][0], rtol=0, atol=1e-9)
    for a, b in zip(outputs[1][1], outputs[0][1]):
        torch.testing.assert_close(a, b, rtol=1e-7, atol=1e-9)


# Table 1 of the paper: (features, matching) -> parameters
PAPER_VARIANTS = {("single", "single"): 4.4e6, ("single", "multiscale"): 4.4e6, ("multiscale", "single"): 4.6e6,
                  ("multiscale", "multiscale"): 4.6e6}


@pytest.mark.parametrize("variant", list(PAPER_VARIANTS))
def test_ablation_variants_have_the_papers_parameter_counts(variant):
    features, matching = variant
    paper = count_parameters(MSDCNet(features=features, matching=matching))
    assert abs(paper - PAPER_VARIANTS[variant]) <= 0.1 * PAPER_VARIANTS[variant]
    # the compact width keeps the same proportions to its own full network
    compact, full = count_parameters(msdcnet_compact(features=features, matching=matching)), \
        count_parameters(msdcnet_compact())
    assert abs(compact / full - PAPER_VARIANTS[variant] / 4.6e6) <= 0.1 * PAPER_VARIANTS[variant] / 4.6e6


@pytest.mark.parametrize("variant", list(PAPER_VARIANTS))
def test_ablation_variants_shapes_ops_and_a_training_step(variant):
    features, matching = variant
    torch.manual_seed(0)
    model = msdcnet_small(features=features, matching=matching, single_2d_blocks=2, single_3d_width=8,
                          single_3d_blocks=2)
    assert model.variant == variant
    assert_ext_and_reference_agree(model)
    model = model.float()
    left, right = torch.rand(2, 3, 64, 96), torch.rand(2, 3, 64, 96)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3)
    before = [p.detach().clone() for p in model.parameters()]
    loss = msdc_smooth_l1(model(left, right), torch.rand(2, 64, 96) * 30, 32)
    loss.backward()
    optimizer.step()
    assert torch.isfinite(loss) and any(not torch.equal(a, b) for a, b in zip(before, model.parameters()))
    with pytest.raises(ValueError, match="features must be 'multiscale' or 'single'"):
        msdcnet_small(features="dense")
