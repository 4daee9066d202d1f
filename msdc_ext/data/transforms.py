"""Training transforms on (left, right, disparity, valid) samples: tensors [3, H, W], [H, W]."""
import torch

__all__ = ["random_crop", "photometric_augment", "horizontal_flip_swap", "StereoTransform"]


def random_crop(sample, height, width, generator=None):
    """The same random crop of all four tensors (the paper's 256x512 by default in StereoTransform)."""
    left = sample[0]
    H, W = left.shape[-2:]
    if H < height or W < width:
        raise ValueError(f"random_crop: image {H}x{W} is smaller than the crop {height}x{width}")
    top = int(torch.randint(H - height + 1, (), generator=generator))
    col = int(torch.randint(W - width + 1, (), generator=generator))
    return tuple(t[..., top: top + height, col: col + width] for t in sample)


def photometric_augment(left, right, generator=None, strength=0.2):
    """Independent brightness, contrast and gamma per view, then clamp to [0, 1]."""
    out = []
    for image in (left, right):
        gain = 1 + strength * (2 * torch.rand((), generator=generator) - 1)
        contrast = 1 + strength * (2 * torch.rand((), generator=generator) - 1)
        gamma = 1 + strength * (2 * torch.rand((), generator=generator) - 1)
        mean = image.mean()
        image = ((image - mean) * contrast + mean) * gain
        out.append(image.clamp(0, 1) ** gamma)
    return out[0], out[1]


def horizontal_flip_swap(left, right, right_disparity, right_valid):
    """A physically correct flip: mirror both views and swap them, so the mirrored right view
    becomes the new left. The new left's disparity is the mirrored *right-view* disparity, which
    the caller must provide; disparities stay positive (never negated)."""
    return (right.flip(-1), left.flip(-1), right_disparity.flip(-1), right_valid.flip(-1))


class StereoTransform:
    """Random crop (256x512 by default), optional photometric augmentation. Images are expected in
    [0, 1] already (the readers and the generator produce that range)."""

    def __init__(self, crop=(256, 512), photometric=False, seed=None):
        self.crop = crop
        self.photometric = photometric
        self.generator = torch.Generator().manual_seed(seed) if seed is not None else None

    def __call__(self, sample):
        if self.crop is not None:
            sample = random_crop(sample, *self.crop, generator=self.generator)
        left, right, disparity, valid = sample
        if self.photometric:
            left, right = photometric_augment(left, right, generator=self.generator)
        return left.contiguous(), right.contiguous(), disparity.contiguous(), valid.contiguous()
