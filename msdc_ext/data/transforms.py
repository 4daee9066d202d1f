"""Training transforms on (left, right, disparity, valid) samples: tensors [3, H, W], [H, W], or batches of them.

The augmentations follow the stereo training recipes that transfer from synthetic data to real
pairs (RAFT-Stereo, CREStereo): colour jitter that is the same in both views most of the time
and different in each view otherwise, occlusion "eraser" patches in the right view, and a small
vertical misalignment of the right view. The ground truth is never changed by them: the network
must learn to see through the mismatch.

Each augmentation draws its random numbers first (``draw_*``, on the CPU, from a generator or torch's global
RNG) and then applies them to a batch on the batch's device, so that a sample's augmentation is fixed by its
draws wherever it runs: the DataLoader workers augment one sample at a time, a GPU data stream a batch at once.
"""
import math

import torch

from ..runtime import upload

__all__ = ["random_crop", "colour_jitter", "photometric_augment", "erase_patches", "vertical_jitter",
           "horizontal_flip_swap", "StereoTransform"]


def _uniform(generator, lo, hi):
    return lo + (hi - lo) * torch.rand((), generator=generator).item()


def _check_crop(height, width, name):
    if not all(isinstance(n, int) and not isinstance(n, bool) and n > 0 for n in (height, width)):
        raise ValueError(f"{name} must be a positive height and width, got {height!r} and {width!r}")


def _draw_crop(generator, size, crop):
    (H, W), (height, width) = size, crop
    if H < height or W < width:
        raise ValueError(f"random_crop: image {W}x{H} is smaller than the crop {width}x{height}")
    return int(torch.randint(H - height + 1, (), generator=generator)), int(torch.randint(W - width + 1, (),
                                                                                          generator=generator))


def random_crop(sample, height, width, generator=None):
    """The same random crop of all four tensors (the paper's 256x512 by default in StereoTransform)."""
    _check_crop(height, width, "random_crop: the crop")
    if len({tuple(t.shape[-2:]) for t in sample}) != 1:
        raise ValueError(f"random_crop: the sample's tensors must share one H x W, got "
                         f"{', '.join(str(tuple(t.shape)) for t in sample)}")
    top, col = _draw_crop(generator, sample[0].shape[-2:], (height, width))
    return tuple(t[..., top: top + height, col: col + width] for t in sample)


_RGB_TO_YIQ = torch.tensor([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
_YIQ_TO_RGB = torch.linalg.inv(_RGB_TO_YIQ)


def _colour_mix(saturation, hue):
    """The RGB matrix of a saturation factor and a hue rotation (radians) of the YIQ chroma plane."""
    c, s = math.cos(hue), math.sin(hue)
    chroma = torch.tensor([[1.0, 0, 0], [0, c * saturation, -s * saturation], [0, s * saturation, c * saturation]])
    return _YIQ_TO_RGB @ chroma @ _RGB_TO_YIQ


def _jitter_images(images, jitters):
    """images [N, 3, H, W], each with its (brightness, contrast, saturation, hue, gamma)."""
    mixes = torch.stack([_colour_mix(saturation, hue) for _, _, saturation, hue, _ in jitters])
    images = torch.einsum("nij,njhw->nihw", upload(mixes.to(images.dtype), images.device), images)
    brightness, contrast, gamma = (upload(torch.tensor([jitter[i] for jitter in jitters], dtype=images.dtype),
                                          images.device).view(-1, 1, 1, 1) for i in (0, 1, 4))
    mean = images.mean((1, 2, 3), keepdim=True)
    images = ((images - mean) * contrast + mean) * brightness
    return images.clamp(0, 1) ** gamma


def colour_jitter(image, brightness, contrast, saturation, hue, gamma):
    """One view's jitter: factors around 1 for brightness, contrast and saturation, `hue` as a
    rotation (radians) of the YIQ chroma plane, then gamma."""
    return _jitter_images(image[None], [(brightness, contrast, saturation, hue, gamma)])[0]


def _draw_jitter(generator, strength=0.4, asymmetric_prob=0.2):
    def draw():
        return (_uniform(generator, 1 - strength, 1 + strength), _uniform(generator, 1 - strength, 1 + strength),
                _uniform(generator, 0, 1.4), _uniform(generator, -0.16, 0.16), _uniform(generator, 0.8, 1.2))

    shared = draw()
    asymmetric = torch.rand((), generator=generator).item() < asymmetric_prob
    return shared, draw() if asymmetric else shared


def photometric_augment(left, right, generator=None, strength=0.4, asymmetric_prob=0.2):
    """Brightness, contrast (each ±strength), saturation (0-1.4), hue (±0.16 rad) and gamma
    (0.8-1.2): drawn once for both views, or independently for each with `asymmetric_prob`."""
    for_left, for_right = _draw_jitter(generator, strength, asymmetric_prob)
    return colour_jitter(left, *for_left), colour_jitter(right, *for_right)


def _draw_patches(generator, size, prob=0.5, max_patches=2, sides=(50, 100)):
    """(top, left, height, width) of 0 to max_patches boxes: none with 1 - prob."""
    if torch.rand((), generator=generator).item() >= prob:
        return []
    H, W = size
    scale = min(1.0, W / 512)
    patches = []
    for _ in range(int(torch.randint(1, max_patches + 1, (), generator=generator))):
        w = max(1, int(_uniform(generator, *sides) * scale))
        h = max(1, int(_uniform(generator, *sides) * scale))
        x0 = int(torch.randint(max(1, W - w + 1), (), generator=generator))
        y0 = int(torch.randint(max(1, H - h + 1), (), generator=generator))
        patches.append((y0, x0, h, w))
    return patches


def _erase(images, patches_of_images):
    """images [N, 3, H, W], each with its boxes filled with its mean colour."""
    if not any(patches_of_images):
        return images
    images = images.clone()
    for image, patches in zip(images, patches_of_images):
        mean = image.mean((1, 2), keepdim=True)
        for y0, x0, h, w in patches:
            image[:, y0: y0 + h, x0: x0 + w] = mean
    return images


def erase_patches(right, generator=None, prob=0.5, max_patches=2, size=(50, 100)):
    """With `prob`, 1 to `max_patches` boxes of the right view (sides in `size` px, scaled down for
    crops narrower than 512) filled with its mean colour: left pixels whose match is hidden."""
    return _erase(right[None], [_draw_patches(generator, right.shape[-2:], prob, max_patches, size)])[0]


def _draw_shift(generator, prob=0.5, max_shift=1.0):
    """A vertical shift in (-max_shift, max_shift) px, or None (with 1 - prob, or no shift at all)."""
    if max_shift <= 0 or torch.rand((), generator=generator).item() >= prob:
        return None
    return _uniform(generator, -max_shift, max_shift)


def _shift_rows(images, shifts):
    """images [N, 3, H, W], each moved by its vertical shift in px (None: kept), linearly between rows."""
    if all(shift is None for shift in shifts):
        return images
    N, C, H, W = images.shape
    wholes = [0 if shift is None else math.floor(shift) for shift in shifts]
    fractions = [0.0 if shift is None else shift - whole for shift, whole in zip(shifts, wholes)]
    rows = upload(torch.tensor(wholes), images.device).view(N, 1) + torch.arange(H, device=images.device)

    def at(rows):
        return images.gather(2, rows.clamp(0, H - 1).view(N, 1, H, 1).expand(N, C, H, W))

    keep, take = (upload(torch.tensor(values, dtype=images.dtype), images.device).view(N, 1, 1, 1)
                  for values in ([1 - f for f in fractions], fractions))
    # an image without a shift takes itself * 1 + its next row * 0: itself, exactly
    return at(rows) * keep + at(rows + 1) * take


def vertical_jitter(right, generator=None, prob=0.5, max_shift=1.0):
    """With `prob`, the right view moved up or down by a sub-pixel amount of at most `max_shift`
    px (linear interpolation between rows, edge rows repeated): imperfect rectification."""
    return _shift_rows(right[None], [_draw_shift(generator, prob, max_shift)])[0]


def horizontal_flip_swap(left, right, right_disparity, right_valid):
    """A physically correct flip: mirror both views and swap them, so the mirrored right view
    becomes the new left. The new left's disparity is the mirrored *right-view* disparity, which
    the caller must provide; disparities stay positive (never negated)."""
    return (right.flip(-1), left.flip(-1), right_disparity.flip(-1), right_valid.flip(-1))


class StereoTransform:
    """Random crop (256x512 by default), then optionally colour jitter, eraser patches and vertical
    jitter. Images are expected in [0, 1] already (the readers and the generator produce that
    range). Randomness comes from `seed`'s generator if given, else from torch's global RNG.

    ``transform(sample)`` augments one sample; ``transform.apply(batch, [transform.draw(size) ...])`` a batch
    [N, ...] on its own device, each sample as its draws say."""

    def __init__(self, crop=(256, 512), photometric=False, seed=None, eraser_prob=0.0, vertical_shift=0.0):
        if crop is not None:
            if not isinstance(crop, (tuple, list)) or len(crop) != 2:
                raise ValueError(f"crop must be (height, width) or None, got {crop!r}")
            _check_crop(*crop, "crop")
            crop = tuple(crop)
        if not 0 <= eraser_prob <= 1 or not vertical_shift >= 0:
            raise ValueError(f"eraser_prob must be in [0, 1] and vertical_shift >= 0, got {eraser_prob} and "
                             f"{vertical_shift}")
        self.crop = crop
        self.photometric = photometric
        self.eraser_prob, self.vertical_shift = eraser_prob, vertical_shift
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def draw(self, size):
        """One sample's random numbers, for images of `size` (H, W), in the order __call__ takes them."""
        g = self.generator
        crop = _draw_crop(g, size, self.crop) if self.crop is not None else None
        size = self.crop if self.crop is not None else size
        return {"crop": crop, "jitter": _draw_jitter(g) if self.photometric else None,
                "patches": _draw_patches(g, size, prob=self.eraser_prob) if self.eraser_prob > 0 else [],
                "shift": _draw_shift(g, max_shift=self.vertical_shift) if self.vertical_shift > 0 else None}

    def apply(self, batch, draws):
        """A batch (left, right, disparity, valid) of [N, 3, H, W] and [N, H, W], augmented as `draws` say."""
        if self.crop is not None and tuple(batch[0].shape[-2:]) != tuple(self.crop):  # else the crop is the frame
            height, width = self.crop
            batch = tuple(torch.stack([t[i, ..., top: top + height, col: col + width]
                                       for i, (top, col) in enumerate(d["crop"] for d in draws)]) for t in batch)
        left, right, disparity, valid = batch
        if self.photometric:
            left = _jitter_images(left, [d["jitter"][0] for d in draws])
            right = _jitter_images(right, [d["jitter"][1] for d in draws])
        right = _erase(right, [d["patches"] for d in draws])
        right = _shift_rows(right, [d["shift"] for d in draws])
        return left.contiguous(), right.contiguous(), disparity.contiguous(), valid.contiguous()

    def __call__(self, sample):
        draws = self.draw(sample[0].shape[-2:])
        return tuple(t[0] for t in self.apply(tuple(t[None] for t in sample), [draws]))
