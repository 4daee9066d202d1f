"""Training transforms on (left, right, disparity, valid) samples: tensors [3, H, W], [H, W].

The augmentations follow the stereo training recipes that transfer from synthetic data to real
pairs (RAFT-Stereo, CREStereo): colour jitter that is the same in both views most of the time
and different in each view otherwise, occlusion "eraser" patches in the right view, and a small
vertical misalignment of the right view. The ground truth is never changed by them: the network
must learn to see through the mismatch.
"""
import math

import torch

__all__ = ["random_crop", "colour_jitter", "photometric_augment", "erase_patches", "vertical_jitter",
           "horizontal_flip_swap", "StereoTransform"]


def _uniform(generator, lo, hi):
    return lo + (hi - lo) * torch.rand((), generator=generator).item()


def random_crop(sample, height, width, generator=None):
    """The same random crop of all four tensors (the paper's 256x512 by default in StereoTransform)."""
    left = sample[0]
    H, W = left.shape[-2:]
    if H < height or W < width:
        raise ValueError(f"random_crop: image {W}x{H} is smaller than the crop {width}x{height}")
    top = int(torch.randint(H - height + 1, (), generator=generator))
    col = int(torch.randint(W - width + 1, (), generator=generator))
    return tuple(t[..., top: top + height, col: col + width] for t in sample)


_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])


def colour_jitter(image, brightness, contrast, saturation, hue, gamma):
    """One view's jitter: factors around 1 for brightness, contrast and saturation, `hue` as a
    rotation (radians) of the YIQ chroma plane, then gamma."""
    c, s = math.cos(hue), math.sin(hue)
    chroma = torch.tensor([[1.0, 0, 0], [0, c * saturation, -s * saturation], [0, s * saturation, c * saturation]])
    mix = torch.linalg.inv(_RGB_TO_YIQ) @ chroma @ _RGB_TO_YIQ
    image = torch.einsum("ij,jhw->ihw", mix.to(image.dtype), image)
    mean = image.mean()
    image = ((image - mean) * contrast + mean) * brightness
    return image.clamp(0, 1) ** gamma


def photometric_augment(left, right, generator=None, strength=0.4, asymmetric_prob=0.2):
    """Brightness, contrast (each ±strength), saturation (0-1.4), hue (±0.16 rad) and gamma
    (0.8-1.2): drawn once for both views, or independently for each with `asymmetric_prob`."""
    def draw():
        return (_uniform(generator, 1 - strength, 1 + strength), _uniform(generator, 1 - strength, 1 + strength),
                _uniform(generator, 0, 1.4), _uniform(generator, -0.16, 0.16), _uniform(generator, 0.8, 1.2))

    shared = draw()
    asymmetric = torch.rand((), generator=generator).item() < asymmetric_prob
    return colour_jitter(left, *shared), colour_jitter(right, *(draw() if asymmetric else shared))


def erase_patches(right, generator=None, prob=0.5, max_patches=2, size=(50, 100)):
    """With `prob`, 1 to `max_patches` boxes of the right view (sides in `size` px, scaled down for
    crops narrower than 512) filled with its mean colour: left pixels whose match is hidden."""
    if torch.rand((), generator=generator).item() >= prob:
        return right
    right = right.clone()
    H, W = right.shape[-2:]
    scale = min(1.0, W / 512)
    mean = right.mean((1, 2), keepdim=True)
    for _ in range(int(torch.randint(1, max_patches + 1, (), generator=generator))):
        w = max(1, int(_uniform(generator, *size) * scale))
        h = max(1, int(_uniform(generator, *size) * scale))
        x0 = int(torch.randint(max(1, W - w + 1), (), generator=generator))
        y0 = int(torch.randint(max(1, H - h + 1), (), generator=generator))
        right[:, y0: y0 + h, x0: x0 + w] = mean
    return right


def vertical_jitter(right, generator=None, prob=0.5, max_shift=1.0):
    """With `prob`, the right view moved up or down by a sub-pixel amount of at most `max_shift`
    px (linear interpolation between rows, edge rows repeated): imperfect rectification."""
    if max_shift <= 0 or torch.rand((), generator=generator).item() >= prob:
        return right
    shift = _uniform(generator, -max_shift, max_shift)
    whole, fraction = math.floor(shift), shift - math.floor(shift)
    H = right.shape[-2]
    rows = torch.arange(H) + whole
    upper = right[:, rows.clamp(0, H - 1)]
    lower = right[:, (rows + 1).clamp(0, H - 1)]
    return upper * (1 - fraction) + lower * fraction


def horizontal_flip_swap(left, right, right_disparity, right_valid):
    """A physically correct flip: mirror both views and swap them, so the mirrored right view
    becomes the new left. The new left's disparity is the mirrored *right-view* disparity, which
    the caller must provide; disparities stay positive (never negated)."""
    return (right.flip(-1), left.flip(-1), right_disparity.flip(-1), right_valid.flip(-1))


class StereoTransform:
    """Random crop (256x512 by default), then optionally colour jitter, eraser patches and vertical
    jitter. Images are expected in [0, 1] already (the readers and the generator produce that
    range). Randomness comes from `seed`'s generator if given, else from torch's global RNG."""

    def __init__(self, crop=(256, 512), photometric=False, seed=None, eraser_prob=0.0, vertical_shift=0.0):
        self.crop = crop
        self.photometric = photometric
        self.eraser_prob, self.vertical_shift = eraser_prob, vertical_shift
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def __call__(self, sample):
        if self.crop is not None:
            sample = random_crop(sample, *self.crop, generator=self.generator)
        left, right, disparity, valid = sample
        if self.photometric:
            left, right = photometric_augment(left, right, generator=self.generator)
        if self.eraser_prob > 0:
            right = erase_patches(right, generator=self.generator, prob=self.eraser_prob)
        if self.vertical_shift > 0:
            right = vertical_jitter(right, generator=self.generator, max_shift=self.vertical_shift)
        return left.contiguous(), right.contiguous(), disparity.contiguous(), valid.contiguous()
