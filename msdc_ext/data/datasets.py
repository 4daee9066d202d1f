"""Stereo datasets: each item is ``(left, right, disparity, valid)`` as float tensors, images
``[3, H, W]`` in [0, 1], disparity and valid (1 = labelled) ``[H, W]``.

- ``SceneFlow``: FlyingThings3D, Driving and Monkaa in their released layout, cleanpass or finalpass,
  train/test by the official split (FlyingThings3D TRAIN, Driving and Monkaa train; FlyingThings3D TEST).
- ``KITTI2012`` / ``KITTI2015``: the ``training/`` folders, split 80/20 into train/val deterministically
  (sorted frame ids, every fifth one to val); ``testing/`` as split "test" (no ground truth).
- ``Middlebury2014``: scene folders with im0.png, im1.png, disp0.pfm and calib.txt.
- ``Synthetic``: the procedural generator of msdc_ext.data.synthetic, optionally cached on disk.

``make_dataset(name, root, split, ...)`` builds any of them by name, for training, evaluation
and the command line alike.
"""
import glob
import math
import os
import re

import numpy as np
import torch
from torch.utils.data import Dataset

from ..runtime import upload
from . import io
from .synthetic import SyntheticConfig, check_seed, draw_scene, render_scenes, render_stereo_pair
from .transforms import horizontal_flip_swap

__all__ = ["SceneFlow", "KITTI2012", "KITTI2015", "Middlebury2014", "Synthetic", "DATASETS", "PAIRS_PER_SEED",
           "LABELLED_PIXELS", "SCORED_SPLITS", "scored_split", "check_occluded", "make_dataset", "held_out_seed",
           "check_held_out_is_new", "motorcycle_pair", "SHIFT_TEST_DISPARITIES", "shift_test_photographs",
           "shifted_pair", "band_limited_noise"]

# synthetic pair i of seed s is rendered from s * PAIRS_PER_SEED + i, and seed s's held-out pairs are
# seed s + 1's first ones: a training set must stay below this size
PAIRS_PER_SEED = 1_000_003


def _image(path):
    return io.image_tensor(io.read_image(path))


LABELLED_PIXELS = ("occ", "noc")  # all labelled pixels (KITTI's disp_occ), or those visible in both views


def check_occluded(occluded, dataset=None):
    """Refuses a labelling that is not one of LABELLED_PIXELS, or "noc" for a `dataset` (by name) that
    has no ground truth of the visible pixels alone."""
    if occluded not in LABELLED_PIXELS:
        raise ValueError(f"occluded must be one of {', '.join(LABELLED_PIXELS)}, got {occluded!r}")
    if occluded == "noc" and dataset in ("sceneflow", "middlebury"):
        raise ValueError(f"occluded: dataset {dataset!r} has no ground truth of visible pixels alone; only synthetic, "
                         "kitti2015 and kitti2012 take 'noc'")


def _require_root(root, expected):
    if not os.path.isdir(root):
        raise FileNotFoundError(f"dataset root {root!r} does not exist; expected the layout {expected}")


def _sample(left, right, disparity, valid, files=()):
    """A sample of float32 tensors; `files`, those it was read from, are named where their sizes differ."""
    if left.shape != right.shape or tuple(disparity.shape[-2:]) != tuple(left.shape[-2:]):
        sizes = ", ".join(f"{t.shape[-1]}x{t.shape[-2]}" for t in (left, right, disparity))
        raise ValueError(f"{', '.join(files)}: the views and the disparity must share one size, got {sizes} (WxH)")
    return left, right, torch.as_tensor(disparity, dtype=torch.float32), torch.as_tensor(valid, dtype=torch.float32)


class _StereoFiles(Dataset):
    """Lists of (left, right, disparity-or-None) paths, read lazily, with an optional transform."""

    def __init__(self, transform=None):
        self.transform = transform
        self.items = []

    def __len__(self):
        return len(self.items)

    def load(self, index):
        raise NotImplementedError

    def __getitem__(self, index):
        sample = self.load(index)
        return self.transform(sample) if self.transform is not None else sample


class SceneFlow(_StereoFiles):
    LAYOUT = ("<root>/{FlyingThings3D,Driving,Monkaa}/frames_{cleanpass,finalpass}/.../{left,right}/NNNN.png "
              "and <root>/<subset>/disparity/.../{left,right}/NNNN.pfm")
    SUBSETS = ("FlyingThings3D", "Driving", "Monkaa")

    def __init__(self, root, split="train", passes="cleanpass", subsets=SUBSETS, transform=None, flip_prob=0.0):
        super().__init__(transform)
        if split not in ("train", "test"):
            raise ValueError(f"split must be 'train' or 'test', got {split!r}")
        if passes not in ("cleanpass", "finalpass"):
            raise ValueError(f"passes must be 'cleanpass' or 'finalpass', got {passes!r}")
        _require_root(root, self.LAYOUT)
        self.flip_prob = flip_prob
        for subset in subsets:
            if subset not in self.SUBSETS:
                raise ValueError(f"unknown Scene Flow subset {subset!r}; expected one of {self.SUBSETS}")
            if subset != "FlyingThings3D" and split == "test":
                continue  # Driving and Monkaa have no official test split
            frames = os.path.join(root, subset, f"frames_{passes}")
            if not os.path.isdir(frames):
                raise FileNotFoundError(f"{frames} is missing; expected the layout {self.LAYOUT}")
            pattern = os.path.join(frames, "TRAIN" if split == "train" else "TEST", "*", "*", "left", "*.png") \
                if subset == "FlyingThings3D" else os.path.join(frames, "**", "left", "*.png")
            for left in sorted(glob.glob(pattern, recursive=True)):
                rel = os.path.relpath(left, frames)
                right = os.path.join(frames, rel.replace(f"left{os.sep}", f"right{os.sep}"))
                disparity = os.path.join(root, subset, "disparity", rel[:-4] + ".pfm")
                self.items.append((left, right, disparity))
        if not self.items:
            raise FileNotFoundError(f"no Scene Flow {split} frames under {root}; expected the layout {self.LAYOUT}")

    def load(self, index):
        left, right, disparity = self.items[index]
        left_image, right_image = _image(left), _image(right)
        flip = self.flip_prob > 0 and torch.rand(()) < self.flip_prob
        if flip:  # the mirrored right view becomes the left one, with its own ground truth
            disparity = disparity.replace(f"{os.sep}left{os.sep}", f"{os.sep}right{os.sep}")
        disp = torch.from_numpy(io.read_pfm(disparity))
        valid = torch.isfinite(disp) & (disp > 0)
        if flip:
            left_image, right_image, disp, valid = horizontal_flip_swap(left_image, right_image, disp, valid)
        return _sample(left_image, right_image, disp, valid, (left, right, disparity))


class _KITTI(_StereoFiles):
    def __init__(self, root, split, left_dir, right_dir, disp_dir, transform):
        super().__init__(transform)
        layout = f"<root>/training/{{{left_dir},{right_dir},{disp_dir}}}/NNNNNN_10.png and <root>/testing/..."
        _require_root(root, layout)
        if split not in ("train", "val", "all", "test"):
            raise ValueError(f"split must be 'train', 'val', 'all' or 'test', got {split!r}")
        folder = os.path.join(root, "testing" if split == "test" else "training")
        lefts = sorted(glob.glob(os.path.join(folder, left_dir, "*_10.png")))
        if not lefts:
            raise FileNotFoundError(f"no frames in {os.path.join(folder, left_dir)}; expected the layout {layout}")
        frames = [os.path.basename(p) for p in lefts]  # matched by name, not listing order
        if split in ("train", "val"):
            frames = [f for i, f in enumerate(frames) if (i % 5 == 4) == (split == "val")]
        for name in frames:
            disparity = None if split == "test" else os.path.join(folder, disp_dir, name)
            self.items.append((os.path.join(folder, left_dir, name), os.path.join(folder, right_dir, name), disparity))

    def load(self, index):
        left, right, disparity = self.items[index]
        left_image, right_image = _image(left), _image(right)
        if disparity is None:
            shape = left_image.shape[1:]
            return _sample(left_image, right_image, torch.zeros(shape), torch.zeros(shape), (left, right))
        disp, valid = io.read_kitti_disparity(disparity)
        return _sample(left_image, right_image, torch.from_numpy(disp), torch.from_numpy(valid),
                       (left, right, disparity))


class KITTI2015(_KITTI):
    """KITTI 2015: image_2 / image_3 / disp_occ_0 (``occluded="noc"`` reads disp_noc_0)."""

    def __init__(self, root, split="train", occluded="occ", transform=None):
        check_occluded(occluded)
        super().__init__(root, split, "image_2", "image_3", f"disp_{occluded}_0", transform)

    def foreground(self, index):
        """The foreground (car) mask of item `index` from training/obj_map, for D1-fg; None without one."""
        left = self.items[index][0]
        path = os.path.join(os.path.dirname(os.path.dirname(left)), "obj_map", os.path.basename(left))
        if not os.path.isfile(path):
            return None
        return torch.from_numpy(io.read_kitti_object_map(path))


class KITTI2012(_KITTI):
    """KITTI 2012: colored_0 / colored_1 / disp_occ (``occluded="noc"`` reads disp_noc)."""

    def __init__(self, root, split="train", occluded="occ", transform=None):
        check_occluded(occluded)
        super().__init__(root, split, "colored_0", "colored_1", f"disp_{occluded}", transform)


class Middlebury2014(_StereoFiles):
    """Scene folders ``<root>/<scene>/{im0.png, im1.png, disp0.pfm, calib.txt}``; inf = no ground
    truth. ``ndisp[i]`` holds each scene's disparity range from calib.txt."""

    LAYOUT = "<root>/<scene>/{im0.png,im1.png,disp0.pfm,calib.txt}"

    def __init__(self, root, transform=None):
        super().__init__(transform)
        _require_root(root, self.LAYOUT)
        self.ndisp = []
        for scene in sorted(os.listdir(root)):
            folder = os.path.join(root, scene)
            if not os.path.isfile(os.path.join(folder, "im0.png")):
                continue
            self.items.append(tuple(os.path.join(folder, f) for f in ("im0.png", "im1.png", "disp0.pfm")))
            self.ndisp.append(self._read_ndisp(os.path.join(folder, "calib.txt")))
        if not self.items:
            raise FileNotFoundError(f"no scene folders with im0.png under {root}; expected {self.LAYOUT}")

    @staticmethod
    def _read_ndisp(path):
        if not os.path.isfile(path):
            raise FileNotFoundError(f"no such file: {path}")
        with open(path) as f:
            match = re.search(r"^ndisp\s*=\s*(\d+)", f.read(), re.MULTILINE)
        if not match:
            raise ValueError(f"{path}: no 'ndisp=' line")
        return int(match.group(1))

    def load(self, index):
        left, right, disparity = self.items[index]
        disp, valid = io.read_middlebury_disparity(disparity)
        return _sample(_image(left), _image(right), torch.from_numpy(disp), torch.from_numpy(valid),
                       (left, right, disparity))


class Synthetic(Dataset):
    """``length`` procedural pairs; item i is rendered from seed ``seed * PAIRS_PER_SEED + i``, so the set
    is fixed by (seed, length, config). With ``cache_dir`` each pair is written once (fp16 images,
    atomically) and read back afterwards: the pre-generated mode for slow CPUs.

    ``occluded`` says which pixels are labelled, as KITTI's disp_occ / disp_noc do: "occ" every pixel
    with 0 < d < max_disp, occluded and out-of-frame ones (x - d < 0) included, as Scene Flow's ground
    truth is; "noc" only those visible in both views."""

    def __init__(self, length, config=None, seed=0, transform=None, flip_prob=0.0, cache_dir=None, occluded="occ"):
        if not 0 < length < PAIRS_PER_SEED:
            raise ValueError(f"length must be positive and below {PAIRS_PER_SEED:,} (where the next seed's pairs "
                             f"start), got {length}")
        seed = check_seed(seed)  # pair i is seed * PAIRS_PER_SEED + i
        check_occluded(occluded)
        self.length, self.config, self.seed, self.occluded = length, config or SyntheticConfig(), seed, occluded
        self.transform, self.flip_prob, self.cache_dir = transform, flip_prob, cache_dir
        if cache_dir:
            os.makedirs(cache_dir, exist_ok=True)

    def __len__(self):
        return self.length

    def _render(self, index):
        seed = self.seed * PAIRS_PER_SEED + index
        if not self.cache_dir:
            return render_stereo_pair(seed, self.config)
        c = self.config
        path = os.path.join(self.cache_dir, f"pair_{c.height}x{c.width}_d{c.max_disp}_{seed}.npz")
        if os.path.isfile(path):
            with np.load(path) as f:
                return {k: torch.from_numpy(f[k]).float() if f[k].dtype == np.float16 else torch.from_numpy(f[k])
                        for k in f.files}
        pair = render_stereo_pair(seed, self.config)
        keep = ("left", "right", "disparity", "valid", "right_disparity", "right_valid")
        arrays = {k: pair[k].numpy().astype(np.float16) if k in ("left", "right") else pair[k].numpy() for k in keep}
        io.write_atomically(path, lambda temporary: np.savez(temporary, **arrays), suffix=".npz")
        return pair

    def __getitem__(self, index):
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} pairs")
        pair = self._render(index)
        if self.flip_prob > 0 and torch.rand(()) < self.flip_prob:
            sample = horizontal_flip_swap(pair["left"], pair["right"], pair["right_disparity"],
                                          self._labelled(pair["right_disparity"], pair["right_valid"]))
        else:
            sample = (pair["left"], pair["right"], pair["disparity"], self._labelled(pair["disparity"], pair["valid"]))
        sample = _sample(*sample)
        return self.transform(sample) if self.transform is not None else sample

    def _labelled(self, disparity, visible):
        return visible if self.occluded == "noc" else (disparity > 0) & (disparity < self.config.max_disp)

    def draw_item(self, item):
        """The CPU part of render_batch for one item (index, augmentation seed): the pair's drawn scene, its flip
        and its augmentation draws, the numbers that __getitem__ takes for them. Cheap to pickle, so DataLoader
        workers can draw while the GPU renders."""
        if self.cache_dir:
            raise ValueError("the device stream (draw_item, render_items, render_batch) renders its pairs; cache_dir "
                             "holds the CPU renderer's")
        index, seed = item
        if not 0 <= index < self.length:
            raise IndexError(f"index {index} out of range for {self.length} pairs")
        with torch.random.fork_rng(devices=[]):  # as _SeededItems draws them for __getitem__
            torch.manual_seed(seed)
            flip = self.flip_prob > 0 and bool(torch.rand(()) < self.flip_prob)
            draws = self.transform.draw((self.config.height, self.config.width)) if self.transform is not None else None
        return draw_scene(self.seed * PAIRS_PER_SEED + index, self.config), flip, draws

    def render_items(self, drawn, device, fused=None):
        """One batch (left, right, disparity, valid) rendered and augmented on `device` from draw_item's items;
        `fused` as render_scenes' (None: on CUDA)."""
        scenes, flips, draws = zip(*drawn)
        fused = torch.device(device).type == "cuda" if fused is None else fused
        pairs = render_scenes(scenes, self.config, device, fused)
        left_view = (pairs["left"], pairs["right"], pairs["disparity"], self._labelled(pairs["disparity"],
                                                                                      pairs["valid"]))
        if any(flips):  # horizontal_flip_swap, pair by pair
            flip = upload(torch.tensor(flips), device)
            swapped = horizontal_flip_swap(pairs["left"], pairs["right"], pairs["right_disparity"],
                                           self._labelled(pairs["right_disparity"], pairs["right_valid"]))
            left_view = tuple(torch.where(flip.view(-1, *[1] * (a.dim() - 1)), b, a)
                              for a, b in zip(left_view, swapped))
        batch = _sample(*left_view)
        return self.transform.apply(batch, list(draws)) if self.transform is not None else batch

    def render_batch(self, items, device, fused=None):
        """The items (index, augmentation seed) of a training stream as one batch (left, right, disparity, valid)
        rendered and augmented on `device`: what the DataLoader gives for them (render_stereo_pairs' pairs, the
        same flips and augmentation draws, from the same seeds), but for the sensor noise, drawn on the device."""
        return self.render_items([self.draw_item(item) for item in items], device, fused)


DATASETS = ("synthetic", "sceneflow", "kitti2015", "kitti2012", "middlebury")


# the splits with ground truth, on which a dataset can be scored (eval's default first), and why others are not
SCORED_SPLITS = {"synthetic": ("val",), "sceneflow": ("test", "train"), "kitti2015": ("val", "train", "all"),
                 "kitti2012": ("val", "train", "all"), "middlebury": ()}
_NOT_SCORED = {("synthetic", "train"): "the pairs it trains on", ("kitti2015", "test"): "it has no ground truth",
               ("kitti2012", "test"): "it has no ground truth"}


def scored_split(name, split, option="split"):
    """The split of dataset `name` to score: `split`, or the default where it is None (None for Middlebury, which
    has no splits). A ValueError, naming `option`, where the split has no ground truth to score."""
    splits = SCORED_SPLITS[name]
    if split is None:
        return splits[0] if splits else None
    if not splits:
        raise ValueError(f"{option} {split!r}: {name} is scored on every scene, with no {option}")
    if split not in splits:
        why = _NOT_SCORED.get((name, split))
        raise ValueError(f"{option} {split!r}: {name} is scored on {', '.join(splits)}{f' ({why})' if why else ''}")
    return split


def make_dataset(name, root="", split="train", *, transform=None, flip_prob=0.0, synthetic=None, size=64, seed=0,
                 occluded="occ"):
    """One dataset by name.

    - "synthetic": `size` procedural pairs of `synthetic` (a SyntheticConfig). Split "train" renders
      from `seed`, split "val" from `seed + 1`, so the held-out pairs never appear in training.
    - "sceneflow": split "train" or "test"; "kitti2015" / "kitti2012": "train", "val", "all" or
      "test"; "middlebury": every scene under `root` (the split is ignored). These need `root`.

    `occluded` picks the labelled pixels of synthetic and KITTI: "occ" all of them (KITTI's disp_occ),
    "noc" only those visible in both views (disp_noc). The other datasets label all pixels.
    """
    if name not in DATASETS:
        raise ValueError(f"dataset must be one of {', '.join(DATASETS)}, got {name!r}")
    check_occluded(occluded, name)
    if name == "synthetic":
        if split not in ("train", "val"):
            raise ValueError(f"the synthetic pairs' split must be 'train' or 'val' (held out), got {split!r}")
        return Synthetic(size, synthetic or SyntheticConfig(), seed=seed if split == "train" else seed + 1,
                         transform=transform, flip_prob=flip_prob, occluded=occluded)
    if not root:
        raise ValueError(f"data_root is required for dataset {name!r}")
    if name == "sceneflow":
        return SceneFlow(root, split, transform=transform, flip_prob=flip_prob)
    if name == "middlebury":
        return Middlebury2014(root, transform=transform)
    return (KITTI2015 if name == "kitti2015" else KITTI2012)(root, split, occluded=occluded, transform=transform)


def held_out_seed(trained_seeds, requested=None):
    """The seed whose held-out synthetic pairs (split "val", rendered from seed + 1) score a network
    that trained on the synthetic pairs of `trained_seeds` (checkpoint.synthetic_seeds): the first
    of them whose held-out pairs none of them rendered, unless a seed is requested. A requested seed
    whose held-out pairs are training pairs of the network is refused."""
    trained = list(trained_seeds)
    if requested is None:
        return next((seed for seed in trained if seed + 1 not in trained), 0)
    check_held_out_is_new(trained, requested, "--seed",
                          f"leave --seed out to take seed {held_out_seed(trained)}'s held-out pairs")
    return requested


def check_held_out_is_new(trained_seeds, seed, option, remedy):
    """Refuses the held-out pairs of `seed` (split "val", rendered from seed + 1) where they are training
    pairs of a network that trained on `trained_seeds`; the error names `option` and ends with `remedy`."""
    if seed + 1 in trained_seeds:
        raise ValueError(f"{option} {seed}: its held-out pairs are the training pairs of seed {seed + 1}, which this "
                         f"network trained on; {remedy}")


def motorcycle_pair():
    """The Middlebury 2014 Motorcycle pair that ships with scikit-image (741x500, ground truth
    7-60 px): (left, right, disparity, valid) like a dataset item, disparity 0 where unknown. For
    evaluation and the demo only: nothing trains, tunes or picks a checkpoint on it."""
    import skimage.data

    left, right, disparity = skimage.data.stereo_motorcycle()
    valid = np.isfinite(disparity) & (disparity > 0)
    return _sample(io.image_tensor(left), io.image_tensor(right), np.where(valid, disparity, 0), valid)


# The shift test: pure horizontal shifts of natural photographs that are not training textures, at whole and
# fractional disparities over the trained range, where a network's sub-pixel bias shows as a median error.
SHIFT_TEST_DISPARITIES = (2, 7, 7.5, 20, 48.25, 90, 150)


def shift_test_photographs(height=384, width=640):
    """{name: [3, height, width]} centre crops of the photographs of the shift test: the Middlebury Motorcycle left
    view and scikit-image's retina photograph, neither among the synthetic pairs' textures (evaluation only)."""
    import skimage.data

    photographs = {"motorcycle_left": skimage.data.stereo_motorcycle()[0], "retina": skimage.data.retina()}
    crops = {}
    for name, image in photographs.items():
        full_height, full_width = image.shape[:2]
        if full_height < height or full_width < width:
            raise ValueError(f"the shift test's photograph {name} is {full_width}x{full_height}, smaller than the "
                             f"asked {width}x{height} (WxH)")
        top, left = (full_height - height) // 2, (full_width - width) // 2
        crops[name] = io.image_tensor(np.ascontiguousarray(image[top:top + height, left:left + width, :3]))
    return crops


def band_limited_noise(frequency, height=256, width=512, seed=0):
    """[3, height, width] noise in [0, 1] whose spatial frequencies lie within a factor 1.4 of `frequency`
    (cycles/px, isotropic, random phases; mean 0.5, std 0.18 before clipping): a texture of one scale, to ask
    whether a network's sub-pixel bias depends on the texture's frequency."""
    if not 0 < frequency <= 0.5 / 1.4:  # the band's ring inside the Nyquist square
        raise ValueError(f"frequency must lie in (0, {0.5 / 1.4:.3f}] cycles/px, got {frequency}")
    g = torch.Generator().manual_seed(seed)
    radius = (torch.fft.fftfreq(height)[:, None].square() + torch.fft.rfftfreq(width)[None, :].square()).sqrt()
    band = ((radius > frequency / 1.4) & (radius < frequency * 1.4)).double()
    if not band.any():
        raise ValueError(f"frequency {frequency} cycles/px is too low for a {width}x{height} (WxH) image: no "
                         "frequency of it lies within a factor 1.4")
    phases = torch.rand(3, height, width // 2 + 1, generator=g, dtype=torch.float64)
    image = torch.fft.irfft2(band * torch.exp(2j * math.pi * phases), s=(height, width))
    image = image / image.flatten(1).std(1)[:, None, None]
    return (0.5 + 0.18 * image).clamp(0, 1).float()


def shifted_pair(image, disparity):
    """(left, right) for a disparity of `disparity` px everywhere: left is `image` [3, H, W] and right(x) =
    left(x + d), bicubic between pixels (exact for a whole d; the right view's last d columns repeat the border),
    so that every left pixel x >= d matches x - d."""
    _, height, width = image.shape
    x = (torch.arange(width, dtype=torch.float64) + disparity) / (width - 1) * 2 - 1
    y = torch.arange(height, dtype=torch.float64) / (height - 1) * 2 - 1
    grid = torch.stack([x[None, :].expand(height, width), y[:, None].expand(height, width)], dim=-1)
    right = torch.nn.functional.grid_sample(image[None].double(), grid[None], mode="bicubic", padding_mode="border",
                                            align_corners=True)[0]
    return image, right.float().clamp(0, 1)
