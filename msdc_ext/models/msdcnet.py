"""MSDC-Net (He et al., "Multi-Scale Dense and Contextual Networks for Automated Disparity Map for
Stereo Matching"), built on the fused msdc_ext ops.

Layout, with the paper's layer numbering (Table 1: 2D layers 1-68, 3D layers 69-97):

* Multi-scale fusion 2D module, weights shared by both views; every conv is conv-BN-ReLU.
  - DSFE (layers 1-51): three stages, each a 5x5 stride-2 conv and a 16-layer 3x3 dense block,
    giving features at 1/2, 1/4 and 1/8. The 1/4 and 1/8 features are bilinearly resized to 1/2
    and concatenated with the 1/2 ones (3 x 32 channels).
  - MSFF (layers 52-68): a 5x5 stride-2 conv with 128 filters to 1/4, then a dense block whose
    output (32 channels) is the unary feature.
* The concatenation cost volume at 1/4 resolution over D/4 disparities (`msdc_ext.cost_volume`).
* Multi-scale residual 3D module (layers 69-97), base 32 channels over four levels (1/4, 1/8,
  1/16, 1/32), features doubling on each subsampling and halving on each upsampling:
  stem (2 convs), residual blocks at level 1 (3 blocks), 2 and 3 (1 block each) between the
  stride-2 subsamplings, a 3x3x3 transposed conv per upsampling with an additive skip from the
  same encoder level, residual blocks on the way up (1 at level 2, 3 at level 1), then three
  convs to a one-channel cost at 1/4 (the last without BN/ReLU).
* Scale recovery to H x W x D and soft-argmin (equation 1).

Choices where the paper is vague, and why:

* Dense block: 16 layers as 4 units of 4 densely connected 3x3 convs ("direct connections between
  four convolutional layers"). Each layer adds `growth = width / 4` channels and a unit outputs the
  concatenation of its four layers, so every unit (and the block) emits `width` channels whatever
  its input, which keeps the 2D module at the paper's base width of 32 without extra 1x1 convs.
* Scale recovery: ``recovery="trilinear"`` (default) upsamples the 1/4 cost trilinearly by 4 in
  (D, H, W) and regresses, fused in `msdc_ext.upsample_soft_argmin`, which never builds the
  full-resolution volume: training memory drops and CPU inference on a full image fits in a few
  GB. ``recovery="deconv"`` is the learned alternative: two stride-2 3x3x3 transposed convs
  (32 -> 16 -> 1 channels) produce the H x W x D cost, followed by `msdc_ext.soft_argmin`; it adds
  a few thousand parameters but materializes the full volume (B x 192 x H x W x 16 activations),
  which is what rules it out for the default. ``recovery="cubic"`` has no parameters either: it
  upsamples the cost along D by cubic convolution (Keys, a = -0.5) on the same grid as the trilinear
  head, bilinearly in H and W, then soft-argmin. Cubic convolution reproduces a quadratic exactly, so
  a cost that is quadratic around its minimum keeps its minimum between the 1/4 bins, where linear
  interpolation adds a 4-px-periodic error that grows with the peak's sharpness
  (benchmarks/shift_bias.py). It builds the full-resolution volume, as the deconv head does. The
  trilinear and cubic heads share every weight, so either initialises the other (``--init``).
* Parameters: 4.72M with the defaults (the paper reports 4.6M); `tests/test_model.py` checks the
  10 % band. The 3D module holds most of them: a 256-channel 3x3x3 layer alone costs 0.9-1.8M, so
  level 4 is reached and left by one strided conv each, with no 256-to-256 layer.

The ablation variants of Table 1 are ``features="single"`` and ``matching="single"``; the paper
gives their parameter counts (4.4M for single-scale 2D with either 3D module, 4.6M for
single-scale 3D with the multi-scale 2D module) but not their layers, so these were chosen:

* ``SingleScale2D``: a 5x5 stride-2 conv, 14 residual blocks of two 3x3 convs at 1/2 resolution,
  and a 5x5 stride-2 conv to the same 32-channel unary features at 1/4 (0.29M parameters). 14
  blocks bring the single-scale-2D + multi-scale-3D network to the paper's 4.4M (4.41M).
* ``SingleScaleResidual3D``: two stem convs to 64 channels and 17 residual blocks of two
  3x3x3 convs, all at 1/4 resolution, then the multi-scale module's head (4.07M). 64 channels and
  17 blocks bring the multi-scale-2D + single-scale-3D network to 4.66M (paper: 4.6M); both
  single-scale modules together give 4.36M (paper: 4.4M). At equal parameters the single-scale
  module does several times the multi-scale one's arithmetic, since all its layers run at 1/4.
* The ``compact`` preset sizes its variants the same way relative to its own total: 22 blocks of
  16 channels in 2D, 16 blocks of 16 channels in 3D (0.359M, 0.358M, 0.372M against 0.372M).

``ops="ext"`` runs the fused msdc_ext kernels, ``ops="reference"`` the pure-PyTorch references
(`msdc_ext.reference`); both give the same output. ``fused_stem=True`` computes the 3D module's
first conv straight from the unary features (`msdc_ext.concat_volume_conv3d`), so the cost volume
is never built; the weights are the same modules either way, so checkpoints load into both.
"""
import torch
import torch.nn as nn
import torch.nn.functional as F

from .. import ops as fused_ops
from .. import reference

__all__ = ["MSDCNet", "msdcnet_small", "msdcnet_compact", "count_parameters", "pad_to_multiple", "crop_to",
           "check_image_pair", "check_max_disp", "RECOVERIES", "cubic_upsample_soft_argmin", "cubic_upsampling_matrix"]


def conv2d_bn_relu(in_channels, out_channels, kernel_size, stride=1):
    return nn.Sequential(
        nn.Conv2d(in_channels, out_channels, kernel_size, stride, kernel_size // 2, bias=False),
        nn.BatchNorm2d(out_channels), nn.ReLU(inplace=True))


def conv3d_bn(in_channels, out_channels, stride=1):
    return nn.Sequential(nn.Conv3d(in_channels, out_channels, 3, stride, 1, bias=False), nn.BatchNorm3d(out_channels))


def conv3d_bn_relu(in_channels, out_channels, stride=1):
    return nn.Sequential(*conv3d_bn(in_channels, out_channels, stride), nn.ReLU(inplace=True))


class DenseUnit(nn.Module):
    """`layers` densely connected 3x3 convs; returns the concatenation of their outputs."""

    def __init__(self, in_channels, growth, layers):
        super().__init__()
        self.layers = nn.ModuleList(conv2d_bn_relu(in_channels + i * growth, growth, 3) for i in range(layers))

    def forward(self, x):
        outputs = []
        for layer in self.layers:
            outputs.append(layer(torch.cat([x, *outputs], 1)))
        return torch.cat(outputs, 1)


class DenseBlock(nn.Sequential):
    """`layers` 3x3 convs in units of `unit_layers`; emits `width` channels."""

    def __init__(self, in_channels, width, layers=16, unit_layers=4):
        if layers % unit_layers or width % unit_layers:
            raise ValueError(f"layers ({layers}) and width ({width}) must be multiples of unit_layers ({unit_layers})")
        growth = width // unit_layers
        super().__init__(*(DenseUnit(in_channels if i == 0 else width, growth, unit_layers)
                           for i in range(layers // unit_layers)))


class MultiScaleFusion2D(nn.Module):
    """DSFE (three 5x5 stride-2 convs, each with a dense block) and MSFF (5x5 stride-2 conv with
    `fusion_channels` filters, dense block). Input [B, 3, H, W] -> unary features [B, width, H/4, W/4]."""

    def __init__(self, width=32, fusion_channels=128, dense_layers=16, unit_layers=4):
        super().__init__()
        self.stages = nn.ModuleList(
            nn.Sequential(conv2d_bn_relu(3 if i == 0 else width, width, 5, 2),
                          DenseBlock(width, width, dense_layers, unit_layers))
            for i in range(3))
        self.fusion = nn.Sequential(conv2d_bn_relu(3 * width, fusion_channels, 5, 2),
                                    DenseBlock(fusion_channels, width, dense_layers, unit_layers))

    def forward(self, image):
        scales, x = [], image
        for stage in self.stages:
            x = stage(x)
            scales.append(x)
        half = scales[0].shape[-2:]
        aggregated = torch.cat(
            [scales[0]] + [F.interpolate(s, size=half, mode="bilinear", align_corners=False) for s in scales[1:]], 1)
        return self.fusion(aggregated)


class ResidualBlock3D(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.body = nn.Sequential(conv3d_bn_relu(channels, channels), conv3d_bn(channels, channels))

    def forward(self, x):
        return F.relu(x + self.body(x), inplace=True)


def upsample3d_bn_relu(in_channels, out_channels):
    return nn.Sequential(
        nn.ConvTranspose3d(in_channels, out_channels, 3, 2, 1, output_padding=1, bias=False),
        nn.BatchNorm3d(out_channels), nn.ReLU(inplace=True))


class _Matching3D(nn.Module):
    """A 3D matching module: `stem` (two convs from the cost volume), `after_stem` and `head`.
    MSDCNet calls the stem itself, so that it can fuse its first conv with the volume."""

    def forward(self, volume):
        """Cost volume [B, 2C, D/4, H/4, W/4] -> matching cost [B, D/4, H/4, W/4]."""
        return self.forward_from_stem(self.stem(volume))

    def forward_from_stem(self, x):
        return self.head(self.after_stem(x))[:, 0]


def matching_head(in_channels, width):
    """Three convs to a one-channel cost, the last without BN/ReLU."""
    return nn.Sequential(conv3d_bn_relu(in_channels, width), conv3d_bn_relu(width, width),
                         nn.Conv3d(width, 1, 3, 1, 1, bias=False))


class MultiScaleResidual3D(_Matching3D):
    """Cost volume [B, 2C, D/4, H/4, W/4] -> matching cost [B, D/4, H/4, W/4] over four levels."""

    def __init__(self, in_channels, base=32, blocks=(3, 1, 1), up_blocks=(3, 1)):
        super().__init__()
        widths = [base, 2 * base, 4 * base, 8 * base]
        self.stem = nn.Sequential(conv3d_bn_relu(in_channels, base), conv3d_bn_relu(base, base))
        self.encoder = nn.ModuleList(nn.Sequential(*(ResidualBlock3D(widths[level]) for _ in range(n)))
                                     for level, n in enumerate(blocks))
        self.down = nn.ModuleList(conv3d_bn_relu(widths[i], widths[i + 1], stride=2) for i in range(3))
        self.up = nn.ModuleList(upsample3d_bn_relu(widths[i + 1], widths[i]) for i in range(3))
        # residual blocks after the merges, finest first: the default (3, 1) gives none to the coarsest merge
        self.decoder = nn.ModuleList(nn.Sequential(*(ResidualBlock3D(widths[level]) for _ in range(n)))
                                     for level, n in enumerate(up_blocks))
        self.head = matching_head(base, base)

    def after_stem(self, x):
        """The level-1 matching features from the stem's output, through the four levels."""
        skips = []
        for level in range(3):
            x = self.encoder[level](x)
            skips.append(x)
            x = self.down[level](x)
        for level in reversed(range(3)):
            x = self.up[level](x) + skips[level]
            if level < len(self.decoder):
                x = self.decoder[level](x)
        return x


class SingleScaleResidual3D(_Matching3D):
    """Table 1's single-scale 3D module: the cost volume stays at 1/4 resolution, with no
    subsampling, no transposed convs and no cross-level skips. Two stem convs to `width` channels,
    `blocks` residual blocks, then the same head as the multi-scale module (from `head_width`)."""

    def __init__(self, in_channels, width=64, blocks=17, head_width=32):
        super().__init__()
        self.stem = nn.Sequential(conv3d_bn_relu(in_channels, width), conv3d_bn_relu(width, width))
        self.body = nn.Sequential(*(ResidualBlock3D(width) for _ in range(blocks)))
        self.head = matching_head(width, head_width)

    def after_stem(self, x):
        return self.body(x)


class ResidualBlock2D(nn.Module):
    def __init__(self, channels):
        super().__init__()
        self.body = nn.Sequential(conv2d_bn_relu(channels, channels, 3),
                                  nn.Conv2d(channels, channels, 3, 1, 1, bias=False), nn.BatchNorm2d(channels))

    def forward(self, x):
        return F.relu(x + self.body(x), inplace=True)


class SingleScale2D(nn.Module):
    """Table 1's single-scale 2D module: the same unary features [B, width, H/4, W/4] with no
    multi-scale fusion. A 5x5 stride-2 conv, `blocks` 3x3 residual blocks at 1/2 resolution, then a
    5x5 stride-2 conv (all conv-BN-ReLU)."""

    def __init__(self, width=32, blocks=14):
        super().__init__()
        self.body = nn.Sequential(conv2d_bn_relu(3, width, 5, 2), *(ResidualBlock2D(width) for _ in range(blocks)),
                                  conv2d_bn_relu(width, width, 5, 2))

    def forward(self, image):
        return self.body(image)


class DeconvRecovery(nn.Module):
    """Learned scale recovery: two stride-2 transposed 3x3x3 convs, [B, 1, D/4, H/4, W/4] -> [B, D, H, W]."""

    def __init__(self, hidden=16):
        super().__init__()
        self.body = nn.Sequential(upsample3d_bn_relu(1, hidden),
                                  nn.ConvTranspose3d(hidden, 1, 3, 2, 1, output_padding=1, bias=False))

    def forward(self, cost):
        return self.body(cost[:, None])[:, 0]


def cubic_upsampling_matrix(size, scale, dtype=torch.float32, device="cpu"):
    """[scale * size, size]: cubic convolution (Keys, a = -0.5) from `size` samples to `scale` times as many, on
    F.interpolate's align_corners=False grid (output j at input (j + 0.5) / scale - 0.5), samples past either end
    taken from the end (as bicubic interpolation does)."""
    a = -0.5
    position = (torch.arange(scale * size, dtype=torch.float64) + 0.5) / scale - 0.5
    first = position.floor()
    matrix = torch.zeros(scale * size, size, dtype=torch.float64)
    for tap in range(-1, 3):
        distance = (position - (first + tap)).abs()
        near = ((a + 2) * distance - (a + 3)) * distance.square() + 1
        far = ((a * distance - 5 * a) * distance + 8 * a) * distance - 4 * a
        weight = torch.where(distance <= 1, near, torch.where(distance < 2, far, torch.zeros_like(distance)))
        source = (first + tap).clamp(0, size - 1).long()
        matrix.index_put_((torch.arange(scale * size), source), weight, accumulate=True)
    return matrix.to(dtype=dtype, device=device)


def cubic_upsample_soft_argmin(cost, scale, soft_argmin, matrix=None):
    """The cubic head: cost [B, D', H', W'] -> disparity [B, s H', s W'] by cubic convolution along D (`matrix`,
    cubic_upsampling_matrix(D', scale), built here if not given), bilinear upsampling in H and W, then
    `soft_argmin` (the fused op or its reference). In float32 for float16/bfloat16 costs and under autocast, as
    the fused trilinear head computes: a cost rounded to bfloat16 moves the softmax's peak."""
    if cost.dtype in (torch.float16, torch.bfloat16):
        cost = cost.float()
    with torch.autocast(cost.device.type, enabled=False):
        if matrix is None:
            matrix = cubic_upsampling_matrix(cost.shape[1], scale, cost.dtype, cost.device)
        along_d = torch.einsum("jk,bkhw->bjhw", matrix.to(cost.dtype), cost)
        return soft_argmin(F.interpolate(along_d, scale_factor=scale, mode="bilinear", align_corners=False))


def _is_int_from(value, least):
    return isinstance(value, int) and not isinstance(value, bool) and value >= least


def check_image_pair(left, right):
    """Refuses a pair that is not two floating-point images [B, 3, H, W] of one size."""
    if left.shape != right.shape or left.dim() != 4 or left.shape[1] != 3:
        raise ValueError(f"left and right must both be [B, 3, H, W], got {tuple(left.shape)} and "
                         f"{tuple(right.shape)}")
    if not (left.is_floating_point() and right.is_floating_point()):
        raise TypeError(f"left and right must be floating-point images in [0, 1], got {left.dtype} and "
                        f"{right.dtype}")


def check_max_disp(max_disp, name="max_disp"):
    """Refuses a disparity range the network can't search, naming the argument `name`."""
    if not isinstance(max_disp, int) or max_disp <= 0 or max_disp % 32:
        raise ValueError(f"{name} must be a positive multiple of 32 (D/4 is subsampled 3 times), got {max_disp}")


# the scale recoveries: the fused trilinear head (the paper's), the cubic one, and learned transposed convs
RECOVERIES = ("trilinear", "cubic", "deconv")


class MSDCNet(nn.Module):
    """MSDC-Net. forward(left, right) with images [B, 3, H, W] in [0, 1], H and W multiples of
    `self.multiple` (use `pad_to_multiple`), returns the disparity [B, H, W] in pixels."""

    multiple = 32  # 1/4 for the volume, then three 3D subsamplings

    def __init__(self, max_disp=192, width=32, fusion_channels=128, dense_layers=16, unit_layers=4, base_3d=32,
                 blocks_3d=(3, 1, 1), up_blocks_3d=(3, 1), recovery="trilinear", ops="ext", fused_stem=False,
                 features="multiscale", matching="multiscale", single_2d_blocks=14, single_3d_width=64,
                 single_3d_blocks=17):
        super().__init__()
        for name, value in (("features", features), ("matching", matching)):
            if value not in ("multiscale", "single"):
                raise ValueError(f"{name} must be 'multiscale' or 'single', got {value!r}")
        check_max_disp(max_disp)
        if recovery not in RECOVERIES:
            raise ValueError(f"recovery must be one of {', '.join(map(repr, RECOVERIES))}, got {recovery!r}")
        if ops not in ("ext", "reference"):
            raise ValueError(f"ops must be 'ext' or 'reference', got {ops!r}")
        for name, value, least in (("width", width, 1), ("fusion_channels", fusion_channels, 1),
                                   ("dense_layers", dense_layers, 1), ("unit_layers", unit_layers, 1),
                                   ("base_3d", base_3d, 1), ("single_2d_blocks", single_2d_blocks, 0),
                                   ("single_3d_width", single_3d_width, 1), ("single_3d_blocks", single_3d_blocks, 0)):
            if not _is_int_from(value, least):
                raise ValueError(f"{name} must be an int >= {least}, got {value!r}")
        for name, value, sizes, meaning in (
                ("blocks_3d", blocks_3d, (3,), "3 ints >= 0, the residual blocks at the encoder's three levels, "
                                               "finest first"),
                ("up_blocks_3d", up_blocks_3d, (0, 1, 2, 3), "0 to 3 ints >= 0, the residual blocks after the "
                                                             "decoder's merges, finest first")):
            if not isinstance(value, (tuple, list)) or len(value) not in sizes or not all(
                    _is_int_from(n, 0) for n in value):
                raise ValueError(f"{name} must be {meaning}, got {value!r}")
        self.max_disp, self.recovery, self.ops, self.fused_stem = max_disp, recovery, ops, fused_stem
        self.variant = (features, matching)
        self.features = MultiScaleFusion2D(width, fusion_channels, dense_layers, unit_layers) \
            if features == "multiscale" else SingleScale2D(width, single_2d_blocks)
        self.matching = MultiScaleResidual3D(2 * width, base_3d, blocks_3d, up_blocks_3d) if matching == "multiscale" \
            else SingleScaleResidual3D(2 * width, single_3d_width, single_3d_blocks, base_3d)
        self.scale_recovery = DeconvRecovery() if recovery == "deconv" else None
        if recovery == "cubic":  # built once, not in every forward; no weight, so not in the state dict
            self.register_buffer("cubic_matrix", cubic_upsampling_matrix(max_disp // 4, 4), persistent=False)
        self._init_weights()

    def _init_weights(self):
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Conv3d, nn.ConvTranspose3d)):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, (nn.BatchNorm2d, nn.BatchNorm3d)):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def _stem(self, left, right):
        """The 3D stem's output from the unary features. With fused_stem, its first conv runs on the
        features without the cost volume (`msdc_ext.concat_volume_conv3d`): the same weights, the
        same result."""
        D, ops = self.max_disp // 4, fused_ops if self.ops == "ext" else reference
        if not self.fused_stem:
            return self.matching.stem(ops.cost_volume(left, right, D))
        (conv, batch_norm, relu), rest = self.matching.stem[0], self.matching.stem[1:]
        return rest(relu(batch_norm(ops.concat_volume_conv3d(left, right, conv.weight, D))))

    def _regress(self, cost):
        """The soft-argmin of equation (1) over the recovered H x W x D cost."""
        ext = self.ops == "ext"
        if self.recovery == "cubic":
            return cubic_upsample_soft_argmin(cost, 4, fused_ops.soft_argmin if ext else reference.soft_argmin,
                                              self.cubic_matrix)
        if self.scale_recovery is None:
            return (fused_ops.upsample_soft_argmin(cost, 4) if ext else reference.upsample_soft_argmin(cost, 4))
        full = self.scale_recovery(cost)
        return fused_ops.soft_argmin(full) if ext else reference.soft_argmin(full)

    def forward(self, left, right):
        check_image_pair(left, right)
        H, W = left.shape[-2:]
        if H % self.multiple or W % self.multiple:
            raise ValueError(f"image height and width must be multiples of {self.multiple}, got {W}x{H} (WxH); "
                             "pad with msdc_ext.models.pad_to_multiple")
        # both views through the shared 2D module in one batch
        features = self.features(torch.cat([left, right], 0))
        batch = left.shape[0]  # slices, not chunk(2): chunk's size guard would fix the batch in an export
        left_features, right_features = features[:batch], features[batch:]
        cost = self.matching.forward_from_stem(self._stem(left_features, right_features))
        return self._regress(cost)


def msdcnet_small(**overrides):
    """A tiny configuration with the same structure, for tests on the CPU."""
    config = dict(max_disp=32, width=8, fusion_channels=16, dense_layers=4, unit_layers=2, base_3d=4,
                  blocks_3d=(1, 1, 1), up_blocks_3d=(1, 1))
    config.update(overrides)
    return MSDCNet(**config)


def msdcnet_compact(**overrides):
    """Half the 2D width and a quarter of the 3D width (0.37M parameters): a configuration that
    trains on a CPU. Its single-scale variants are sized as the paper width's are (see MSDCNet)."""
    config = dict(width=16, fusion_channels=64, dense_layers=8, unit_layers=4, base_3d=8, blocks_3d=(1, 1, 1),
                  up_blocks_3d=(1, 1), single_2d_blocks=22, single_3d_width=16, single_3d_blocks=16)
    config.update(overrides)
    return MSDCNet(**config)


def count_parameters(model):
    return sum(p.numel() for p in model.parameters())


def pad_to_multiple(image, multiple=MSDCNet.multiple):
    """Pads [B, C, H, W] on the top and right to multiples of `multiple` (replicate), so that the
    original image sits at [..., -H:, :W]. Returns (padded, (H, W))."""
    H, W = image.shape[-2:]
    pad_h, pad_w = -H % multiple, -W % multiple
    return F.pad(image, (0, pad_w, pad_h, 0), mode="replicate"), (H, W)


def crop_to(disparity, size):
    """Undoes pad_to_multiple on a [B, H', W'] disparity."""
    H, W = size
    return disparity[..., disparity.shape[-2] - H:, :W]
