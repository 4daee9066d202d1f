import os

import numpy as np
import pytest
import torch

from msdc_ext.data import datasets, io, synthetic, transforms
from msdc_ext.data.synthetic import SyntheticConfig, draw_scene, render_scenes, render_stereo_pair, render_stereo_pairs


def test_pfm_round_trip_grey_and_colour(tmp_path):
    grey = np.random.rand(5, 7).astype(np.float32) * 100
    colour = np.random.rand(4, 3, 3).astype(np.float32)
    io.write_pfm(tmp_path / "g.pfm", grey)
    io.write_pfm(tmp_path / "c.pfm", colour)
    np.testing.assert_array_equal(io.read_pfm(str(tmp_path / "g.pfm")), grey)
    np.testing.assert_array_equal(io.read_pfm(str(tmp_path / "c.pfm")), colour)


def test_pfm_big_endian_rows_bottom_to_top(tmp_path):
    # Written by hand, as Scene Flow's files are: big-endian (positive scale), last row first.
    image = np.array([[1, 2, 3], [4, 5, 6]], dtype=np.float32)
    path = tmp_path / "be.pfm"
    path.write_bytes(b"Pf\n3 2\n1.0\n" + np.flipud(image).astype(">f4").tobytes())
    np.testing.assert_array_equal(io.read_pfm(str(path)), image)


def test_pfm_errors_name_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.pfm"):
        io.read_pfm(str(tmp_path / "missing.pfm"))
    bad = tmp_path / "bad.pfm"
    bad.write_bytes(b"P6\n3 2\n255\n" + bytes(18))
    with pytest.raises(ValueError, match="bad.pfm.*not a PFM"):
        io.read_pfm(str(bad))
    short = tmp_path / "short.pfm"
    short.write_bytes(b"Pf\n3 2\n-1\n" + bytes(8))
    with pytest.raises(ValueError, match="short.pfm: truncated"):
        io.read_pfm(str(short))
    ragged = tmp_path / "ragged.pfm"  # ends inside a value
    ragged.write_bytes(b"Pf\n3 2\n-1\n" + bytes(10))
    with pytest.raises(ValueError, match="ragged.pfm: truncated PFM, 2 of 6 values"):
        io.read_pfm(str(ragged))
    with pytest.raises(IsADirectoryError, match="is a folder, not a file"):
        io.read_pfm(str(tmp_path))


def test_a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "kept.txt"
    path.write_text("old")

    def half_then_fail(temporary):
        with open(temporary, "w") as f:
            f.write("half")
        raise OSError("disk full")

    with pytest.raises(OSError, match="disk full"):
        io.write_atomically(str(path), half_then_fail)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["kept.txt"]
    folder = tmp_path / "folder"
    folder.mkdir()
    with pytest.raises(IsADirectoryError):  # the rename fails: the written temporary goes too
        io.write_atomically(str(folder), lambda temporary: open(temporary, "w").close())
    assert sorted(p.name for p in tmp_path.iterdir()) == ["folder", "kept.txt"]


def test_kitti_png_round_trip_and_invalid_pixels(tmp_path):
    disparity = np.array([[0.0, 1.5, 100.25], [255.99, 7.0, 3.0]], dtype=np.float32)
    valid = np.array([[True, True, True], [True, False, True]])
    path = str(tmp_path / "000000_10.png")
    io.write_kitti_disparity(path, disparity, valid)
    raw = io._cv2().imread(path, io._cv2().IMREAD_UNCHANGED)
    assert raw.dtype == np.uint16 and raw[0, 1] == 384 and raw[1, 1] == 0 and raw[0, 0] == 1
    read, read_valid = io.read_kitti_disparity(path)
    np.testing.assert_array_equal(read_valid, valid)
    np.testing.assert_allclose(read[valid], np.maximum(disparity[valid], 1 / 256), atol=1 / 512)
    io.write_kitti_disparity(path, np.array([[300.0, -2.0, np.nan]]))  # beyond the format: its largest, smallest
    raw = io._cv2().imread(path, io._cv2().IMREAD_UNCHANGED)
    assert raw.tolist() == [[65535, 1, 0]]


def test_kitti_png_rejects_8_bit(tmp_path):
    path = str(tmp_path / "eight.png")
    io._cv2().imwrite(path, np.zeros((2, 2), np.uint8))
    with pytest.raises(ValueError, match="eight.png.*uint16"):
        io.read_kitti_disparity(path)


def test_middlebury_inf_is_invalid(tmp_path):
    disparity = np.array([[7.5, np.inf], [60.0, 12.0]], dtype=np.float32)
    io.write_pfm(tmp_path / "disp0.pfm", disparity)
    read, valid = io.read_middlebury_disparity(str(tmp_path / "disp0.pfm"))
    np.testing.assert_array_equal(valid, [[True, False], [True, True]])
    assert read[0, 1] == 0 and read[1, 0] == 60.0


def test_read_image_refuses_a_float_image(tmp_path):
    path = str(tmp_path / "float.tiff")
    assert io._cv2().imwrite(path, np.full((4, 4, 3), 0.5, np.float32))
    with pytest.raises(ValueError, match="float.tiff: a float32 image; expected an 8- or 16-bit one"):
        io.read_image(path)


def test_read_image_rgb_in_unit_range(tmp_path):
    bgr = np.zeros((2, 3, 3), np.uint8)
    bgr[..., 0] = 255  # blue in OpenCV's order
    io._cv2().imwrite(str(tmp_path / "im0.png"), bgr)
    rgb = io.read_image(str(tmp_path / "im0.png"))
    assert rgb.dtype == np.float32 and rgb.shape == (2, 3, 3)
    np.testing.assert_array_equal(rgb[..., 2], 1.0)
    np.testing.assert_array_equal(rgb[..., 0], 0.0)
    with pytest.raises(ValueError, match="garbage.png"):
        (tmp_path / "garbage.png").write_bytes(b"not an image")
        io.read_image(str(tmp_path / "garbage.png"))


# ---- datasets, on tiny trees written in the real formats -------------------------------------


def _png(path, height=6, width=8, value=None):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    image = np.full((height, width, 3), value, np.uint8) if value is not None else \
        np.random.randint(0, 255, (height, width, 3), np.uint8)
    io._cv2().imwrite(str(path), image)


def _pfm(path, array):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    io.write_pfm(str(path), array)


def _scene_flow_tree(root):
    for split, scene, frame in (("TRAIN", "A/0000", "0006"), ("TRAIN", "B/0001", "0007"), ("TEST", "A/0002", "0006")):
        for view in ("left", "right"):
            _png(root / "FlyingThings3D" / "frames_cleanpass" / split / scene / view / f"{frame}.png")
            _pfm(root / "FlyingThings3D" / "disparity" / split / scene / view / f"{frame}.pfm",
                 np.full((6, 8), 3.5 if view == "left" else 2.5, np.float32))
    for view in ("left", "right"):
        _png(root / "Driving" / "frames_cleanpass" / "15mm_focallength" / "scene_forwards" / "fast" / view / "0001.png")
        _pfm(root / "Driving" / "disparity" / "15mm_focallength" / "scene_forwards" / "fast" / view / "0001.pfm",
             np.full((6, 8), 9.0, np.float32))
        _png(root / "Monkaa" / "frames_cleanpass" / "eating_x2" / view / "0000.png")
        _pfm(root / "Monkaa" / "disparity" / "eating_x2" / view / "0000.pfm", np.full((6, 8), 1.0, np.float32))


def test_scene_flow_official_split(tmp_path):
    _scene_flow_tree(tmp_path)
    train = datasets.SceneFlow(str(tmp_path), split="train")
    test = datasets.SceneFlow(str(tmp_path), split="test")
    assert len(train) == 4 and len(test) == 1  # FT3D TRAIN x2 + Driving + Monkaa; FT3D TEST
    left, right, disparity, valid = train[0]
    assert left.shape == (3, 6, 8) and left.dtype == torch.float32 and 0 <= left.min() and left.max() <= 1
    assert disparity.shape == (6, 8) and torch.all(disparity == 3.5) and valid.dtype == torch.float32
    assert torch.all(valid == 1)
    flipped = datasets.SceneFlow(str(tmp_path), split="test", flip_prob=1.0)[0]
    assert torch.all(flipped[2] == 2.5)  # the right view's disparity, mirrored: never negated
    assert torch.equal(flipped[0], test[0][1].flip(-1))
    with pytest.raises(FileNotFoundError, match="frames_finalpass"):
        datasets.SceneFlow(str(tmp_path), passes="finalpass")


def test_missing_roots_name_the_expected_layout(tmp_path):
    for make in (datasets.SceneFlow, datasets.KITTI2015, datasets.KITTI2012, datasets.Middlebury2014):
        with pytest.raises(FileNotFoundError, match="expected"):
            make(str(tmp_path / "nowhere"))


def _kitti_tree(root, left_dir, right_dir, disp_dir, frames=10):
    for i in range(frames):
        name = f"{i:06d}_10.png"
        _png(root / "training" / left_dir / name, value=i)
        _png(root / "training" / right_dir / name)
        disparity = np.zeros((6, 8), np.float32)
        disparity[:, 2:] = i + 1  # value tells which frame was read; columns 0-1 invalid
        os.makedirs(root / "training" / disp_dir, exist_ok=True)
        io.write_kitti_disparity(str(root / "training" / disp_dir / name), disparity, disparity > 0)
    _png(root / "testing" / left_dir / "000000_10.png")
    _png(root / "testing" / right_dir / "000000_10.png")


@pytest.mark.parametrize("cls,dirs", [(datasets.KITTI2015, ("image_2", "image_3", "disp_occ_0")),
                                      (datasets.KITTI2012, ("colored_0", "colored_1", "disp_occ"))])
def test_kitti_deterministic_split_matched_by_name(tmp_path, cls, dirs):
    _kitti_tree(tmp_path, *dirs)
    train, val = cls(str(tmp_path), split="train"), cls(str(tmp_path), split="val")
    assert len(train) == 8 and len(val) == 2
    assert [os.path.basename(p[0]) for p in val.items] == ["000004_10.png", "000009_10.png"]
    for dataset in (train, val):
        for (left_path, _, _), (_, _, disparity, valid) in zip(dataset.items, dataset):
            frame = int(os.path.basename(left_path)[:6])
            assert disparity[0, 5] == frame + 1  # the disparity of the same frame, by name
            assert torch.all(valid[:, :2] == 0) and torch.all(valid[:, 2:] == 1)
    left, right, disparity, valid = cls(str(tmp_path), split="test")[0]
    assert left.shape == (3, 6, 8) and torch.all(valid == 0)
    name = "kitti2015" if cls is datasets.KITTI2015 else "kitti2012"
    with pytest.raises(ValueError, match="occluded must be one of occ, noc, got 'all'"):
        cls(str(tmp_path), occluded="all")
    noc = datasets.make_dataset(name, str(tmp_path), "train", occluded="noc")  # --occluded noc reads disp_noc
    assert [os.path.basename(os.path.dirname(p[2])) for p in noc.items] == [dirs[2].replace("occ", "noc")] * 8


def test_kitti_missing_right_image_names_the_file(tmp_path):
    _kitti_tree(tmp_path, "image_2", "image_3", "disp_occ_0", frames=5)
    os.remove(tmp_path / "training" / "image_3" / "000001_10.png")
    dataset = datasets.KITTI2015(str(tmp_path), split="all")
    with pytest.raises(FileNotFoundError, match="000001_10.png"):
        dataset[1]


def test_middlebury_scenes_and_ndisp(tmp_path):
    for scene, ndisp in (("Adirondack", 290), ("Motorcycle", 280)):
        _png(tmp_path / scene / "im0.png")
        _png(tmp_path / scene / "im1.png")
        disparity = np.full((6, 8), 40.0, np.float32)
        disparity[0, 0] = np.inf
        _pfm(tmp_path / scene / "disp0.pfm", disparity)
        (tmp_path / scene / "calib.txt").write_text(
            f"cam0=[1 0 0]\ndoffs=0\nbaseline=193\nwidth=8\nheight=6\nndisp={ndisp}\n")
    dataset = datasets.Middlebury2014(str(tmp_path))
    assert len(dataset) == 2 and dataset.ndisp == [290, 280]
    _, _, disparity, valid = dataset[0]
    assert valid[0, 0] == 0 and disparity[0, 0] == 0 and valid[1, 1] == 1 and disparity[1, 1] == 40


# ---- synthetic generator ---------------------------------------------------------------------

SMALL = SyntheticConfig(height=64, width=128, max_disp=48, objects=(2, 5))


def _warp(source, disparity, sign):
    H, W = disparity.shape
    y, x = torch.meshgrid(torch.arange(H).float(), torch.arange(W).float(), indexing="ij")
    grid = torch.stack([(x + sign * disparity) / (W - 1) * 2 - 1, y / (H - 1) * 2 - 1], -1)
    return torch.nn.functional.grid_sample(source[None], grid[None], align_corners=True)[0]


@pytest.mark.parametrize("seed", range(6))
def test_synthetic_ground_truth_is_exact(seed):
    """Warping the right view by the GT disparity reproduces the left at every visible pixel, up
    to bilinear interpolation error (which only the layer boundaries make large)."""
    config = SyntheticConfig(height=64, width=128, max_disp=48, objects=(2, 5), photometric=False)
    pair = render_stereo_pair(seed, config)
    for source, target, disparity, valid, sign in (
            (pair["right"], pair["left"], pair["disparity"], pair["valid"], -1),
            (pair["left"], pair["right"], pair["right_disparity"], pair["right_valid"], 1)):
        error = (_warp(source, disparity, sign) - target).abs().amax(0)[valid]
        assert valid.float().mean() > 0.3
        # Bilinear samples that straddle a layer boundary mix two surfaces: a thin band of pixels.
        assert error.median() < 0.005 and (error < 0.05).float().mean() > 0.93


def test_synthetic_masks_partition_the_pixels():
    pair = render_stereo_pair(3, SMALL)
    d = pair["disparity"]
    labelled = pair["valid"] | pair["occluded"] | pair["out_of_frame"]
    invalid_range = (d <= 0) | (d >= SMALL.max_disp)
    assert torch.all(labelled | invalid_range)  # every pixel: valid GT, occluded or invalid
    assert not torch.any(pair["valid"] & (pair["occluded"] | pair["out_of_frame"]))
    assert torch.all(pair["out_of_frame"] == (torch.arange(SMALL.width)[None, :] - d < 0))
    assert pair["occluded"].any() and d.max() > 20  # objects stand out and hide the background
    assert (d - d.round()).abs().max() > 0.1  # sub-pixel disparities


def test_synthetic_is_deterministic_by_seed():
    a, b, c = render_stereo_pair(7, SMALL), render_stereo_pair(7, SMALL), render_stereo_pair(8, SMALL)
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not torch.equal(a["left"], c["left"])


def test_a_seed_is_a_whole_number_in_range():
    """A float would be truncated onto another pair's seed, and a negative one would wrap onto a large one."""
    assert torch.equal(render_stereo_pair(np.int64(7), SMALL)["left"], render_stereo_pair(7, SMALL)["left"])
    for seed, error, message in ((7.5, TypeError, "seed must be an int, got float 7.5"),
                                 (True, TypeError, "seed must be an int, got bool True"),
                                 (-1, ValueError, r"seed must lie in \[0, 2\*\*63\), got -1"),
                                 (2**63, ValueError, r"seed must lie in \[0, 2\*\*63\)")):
        for render, seeds in ((render_stereo_pair, seed), (draw_scene, seed), (render_stereo_pairs, [3, seed])):
            with pytest.raises(error, match=message):
                render(seeds, SMALL)
    for seed, error in ((-1, ValueError), (0.5, TypeError)):
        with pytest.raises(error, match=f"seed must .* {seed}"):
            datasets.Synthetic(3, SMALL, seed=seed)
    assert datasets.Synthetic(3, SMALL, seed=np.int64(2)).seed == 2


def test_synthetic_dataset_cache_and_flip(tmp_path):
    fresh = datasets.Synthetic(3, SMALL, seed=1)
    cached = datasets.Synthetic(3, SMALL, seed=1, cache_dir=str(tmp_path))
    first = cached[2]
    assert len(list(tmp_path.glob("*.npz"))) == 1
    again = cached[2]  # read back from the cache
    for x, y in zip(fresh[2], first):
        assert torch.equal(x, y)  # the first read renders
    for image in (0, 1):  # the cache keeps images in fp16, disparity and masks exactly
        assert torch.equal(again[image], first[image].half().float())
    assert torch.equal(again[2], first[2]) and torch.equal(again[3], first[3])
    flipped = datasets.Synthetic(3, SMALL, seed=1, flip_prob=1.0)[2]
    pair = render_stereo_pair(1 * datasets.PAIRS_PER_SEED + 2, SMALL)
    assert torch.equal(flipped[0], pair["right"].flip(-1)) and torch.equal(flipped[2], pair["right_disparity"].flip(-1))
    assert flipped[2].min() >= 0
    with pytest.raises(IndexError):
        fresh[3]
    with pytest.raises(ValueError, match="split must be 'train' or 'val'"):
        datasets.make_dataset("synthetic", split="test")
    for length in (0, datasets.PAIRS_PER_SEED):  # more would reach the next seed's pairs
        with pytest.raises(ValueError, match="length must be positive and below 1,000,003"):
            datasets.Synthetic(length, SMALL)


def test_synthetic_labels_occluded_pixels_unless_told_noc():
    seed = 1 * datasets.PAIRS_PER_SEED + 2
    pair = render_stereo_pair(seed, SMALL)
    in_range = (pair["disparity"] > 0) & (pair["disparity"] < SMALL.max_disp)
    every = datasets.Synthetic(3, SMALL, seed=1)[2][3].bool()
    visible = datasets.Synthetic(3, SMALL, seed=1, occluded="noc")[2][3].bool()
    assert torch.equal(every, in_range) and torch.equal(visible, pair["valid"])
    assert (every & pair["out_of_frame"]).any() and (every & pair["occluded"]).any()  # labelled, as in Scene Flow
    flipped = datasets.Synthetic(3, SMALL, seed=1, flip_prob=1.0)[2]  # the right view's labels, all of them
    right_in_range = (pair["right_disparity"] > 0) & (pair["right_disparity"] < SMALL.max_disp)
    assert torch.equal(flipped[3].bool(), right_in_range.flip(-1))
    flipped_visible = datasets.Synthetic(3, SMALL, seed=1, flip_prob=1.0, occluded="noc")[2]
    assert torch.equal(flipped_visible[3].bool(), pair["right_valid"].flip(-1))
    assert datasets.make_dataset("synthetic", split="val", synthetic=SMALL, size=2, occluded="noc").occluded == "noc"
    with pytest.raises(ValueError, match="occluded must be one of occ, noc, got 'all'"):
        datasets.Synthetic(3, SMALL, occluded="all")
    with pytest.raises(ValueError, match="occluded: dataset 'sceneflow' has no ground truth of visible pixels"):
        datasets.make_dataset("sceneflow", "/nowhere", occluded="noc")


def test_crops_and_transform_options_are_checked():
    sample = datasets.Synthetic(1, SMALL)[0]
    for height, width in ((0, 64), (-32, 64), (32.0, 64)):
        with pytest.raises(ValueError, match="random_crop: the crop must be a positive height and width"):
            transforms.random_crop(sample, height, width)
    with pytest.raises(ValueError, match=r"random_crop: the sample's tensors must share one H x W, got \(3, 64, 128\), "
                                         r"\(3, 64, 90\)"):
        transforms.random_crop((sample[0], sample[1][..., :90], *sample[2:]), 32, 64)
    for options, message in ((dict(crop=(0, 64)), "crop must be a positive height and width"),
                             (dict(crop=256), "crop must be \\(height, width\\) or None, got 256"),
                             (dict(eraser_prob=2.0), "eraser_prob must be in \\[0, 1\\]"),
                             (dict(vertical_shift=-1.0), "vertical_shift >= 0")):
        with pytest.raises(ValueError, match=message):
            transforms.StereoTransform(**options)


def test_random_crop_and_transform():
    sample = datasets.Synthetic(1, SMALL)[0]
    out = transforms.StereoTransform(crop=(32, 64), photometric=True, seed=0)(sample)
    assert out[0].shape == (3, 32, 64) and out[2].shape == (32, 64)
    assert 0 <= out[0].min() and out[0].max() <= 1
    with pytest.raises(ValueError, match="smaller than the crop"):
        transforms.random_crop(sample, 128, 64)


def test_output_writers(tmp_path):
    disparity = np.linspace(0, 50, 6 * 8, dtype=np.float32).reshape(6, 8)
    valid = np.ones((6, 8), bool)
    valid[0, 0] = False
    io.write_npy(tmp_path / "d.npy", disparity)
    np.testing.assert_array_equal(np.load(tmp_path / "d.npy"), disparity)
    colour = io.colorize_disparity(disparity, max_disp=50, valid=valid)
    assert colour.shape == (6, 8, 3) and colour.dtype == np.uint8 and not colour[0, 0].any()
    assert not np.array_equal(colour[1, 0], colour[5, 7])  # near and far differ
    error = io.colorize_error(disparity + np.where(np.arange(8) > 3, 10, 0), disparity, valid)
    assert not error[0, 0].any() and not np.array_equal(error[2, 1], error[2, 6])
    io.write_png(tmp_path / "c.png", colour)
    np.testing.assert_array_equal(io._cv2().imread(str(tmp_path / "c.png")), colour)


@pytest.mark.parametrize("seed", range(8))
def test_synthetic_crops_equal_full_frame_evaluation(seed):
    """The renderer evaluates each layer only inside its (shifted) bounding box; the result must be
    what evaluating every layer on the whole frame gives, in both views and for the occlusion mask,
    including objects that stick out of the left frame but are seen in the right one."""
    import msdc_ext.data.synthetic as synthetic

    config = SyntheticConfig(height=96, width=160, max_disp=64, objects=(4, 8), photometric=False)
    layers = synthetic._make_layers(torch.Generator().manual_seed(seed), config)
    y, x = torch.meshgrid(torch.arange(96.0), torch.arange(160.0), indexing="ij")

    def full_frame(source_of):
        best_d, best_k = torch.full_like(y, -1.0), torch.zeros_like(y, dtype=torch.long)
        for k, layer in enumerate(layers):
            source = source_of(layer)
            d = layer.disparity(source, y)
            wins = layer.mask(source, y) & (d > best_d)
            best_d, best_k = torch.where(wins, d, best_d), torch.where(wins, k, best_k)
        return best_k, best_d

    for view, source_of in (("left", lambda layer: x), ("right", lambda layer: layer.source_x(x, y))):
        k, d, _ = synthetic._front(layers, x, y, view)
        want_k, want_d = full_frame(source_of)
        assert torch.equal(k, want_k) and torch.equal(d, want_d)
    left_k, disparity, _ = synthetic._front(layers, x, y, "left")
    match = x - disparity
    occluded = torch.zeros_like(left_k, dtype=torch.bool)
    for k, layer in enumerate(layers):
        source = layer.source_x(match, y)
        occluded |= layer.mask(source, y) & (layer.disparity(source, y) > disparity + 1e-3) & (left_k != k)
    in_frame = match >= 0  # out-of-frame pixels are masked separately
    assert torch.equal(synthetic._hidden(layers, left_k, disparity, match, y, "right") & in_frame, occluded & in_frame)


def test_augmentations_do_what_they_say():
    generator = torch.Generator().manual_seed(0)
    image = torch.rand(3, 64, 128, generator=generator)
    # colour jitter: one draw for both views unless asymmetric
    same_left, same_right = transforms.photometric_augment(image, image.clone(), generator, asymmetric_prob=0.0)
    assert torch.equal(same_left, same_right) and not torch.equal(same_left, image)
    left, right = transforms.photometric_augment(image, image.clone(), generator, asymmetric_prob=1.0)
    assert not torch.equal(left, right) and 0 <= left.min() and left.max() <= 1
    identity = transforms.colour_jitter(image, 1.0, 1.0, 1.0, 0.0, 1.0)
    torch.testing.assert_close(identity, image, rtol=0, atol=1e-5)
    # eraser: 1-2 boxes of the right view become its mean colour, the rest is untouched
    erased = transforms.erase_patches(image, generator, prob=1.0)
    changed = (erased != image).any(0)
    assert 0 < changed.float().mean() < 0.5
    torch.testing.assert_close(erased[:, changed], image.mean((1, 2))[:, None].expand(3, int(changed.sum())))
    assert torch.equal(transforms.erase_patches(image, generator, prob=0.0), image)
    # vertical misalignment: a sub-pixel shift of the rows, edge rows repeated
    shifted = transforms.vertical_jitter(image, generator, prob=1.0, max_shift=1.0)
    rows = torch.arange(64, dtype=torch.float32)[None, :, None].expand(3, 64, 128)
    moved = transforms.vertical_jitter(rows, torch.Generator().manual_seed(0), prob=1.0, max_shift=1.0) - rows
    assert moved[:, 1:-1].abs().max() <= 1 and torch.allclose(moved[:, 1:-1], moved[0, 1, 0].expand(3, 62, 128))
    assert not torch.equal(shifted, image)


def test_synthetic_surfaces_and_view_effects():
    import msdc_ext.data.synthetic as synthetic

    config = SyntheticConfig(height=96, width=160, max_disp=64, objects=(8, 8), thin_prob=1.0, photometric=False)
    kinds = {layer.kind for seed in range(6) for layer in synthetic._make_layers(torch.Generator().manual_seed(seed),
                                                                                 config)}
    assert {"bar", "lattice"} <= kinds and not kinds & {"ellipse", "rectangle", "polygon", "blob"}
    flat, repeated = (synthetic._TextureRecipe(kind, synthetic._DRAWS[kind](torch.Generator().manual_seed(0), 144, 288),
                                               (3, 144, 288)).paint() for kind in ("flat", "repetitive"))
    assert flat.std((1, 2)).max() < 0.05 and repeated.std((1, 2)).max() > 0.1  # per channel
    # the same scene with and without the view effects: the geometry is the same, the right view is not
    effects = SyntheticConfig(height=64, width=128, max_disp=48, objects=(4, 4), specular_prob=1.0)
    plain = SyntheticConfig(height=64, width=128, max_disp=48, objects=(4, 4), specular_prob=1.0, photometric=False)
    a, b = render_stereo_pair(3, effects), render_stereo_pair(3, plain)
    assert torch.equal(a["disparity"], b["disparity"]) and torch.equal(a["valid"], b["valid"])
    assert (a["right"] - b["right"]).abs().mean() > 0.01
    with pytest.raises(ValueError, match="_prob"):
        SyntheticConfig(natural_texture_prob=0.6, flat_texture_prob=0.5)


def test_synthetic_disparities_cover_the_range():
    config = SyntheticConfig(height=128, width=256, max_disp=96)
    disparities = torch.cat([render_stereo_pair(seed, config)["disparity"][render_stereo_pair(seed, config)["valid"]]
                             for seed in range(4)])
    assert (disparities >= 48).float().mean() > 0.15 and (disparities < 48).float().mean() > 0.15


GEOMETRY = ("disparity", "right_disparity")
MASKS = ("occluded", "out_of_frame", "valid", "right_valid")


def assert_same_scenes(batch, seeds, config, mask_slack=0):
    """Each pair of the batch has the disparities of render_stereo_pair(seed) to 1e-4 px and its masks, but for
    at most `mask_slack` of the pixels (those that float rounding moves across a mask's edge)."""
    for i, seed in enumerate(seeds):
        single = render_stereo_pair(seed, config)
        for key in GEOMETRY:
            torch.testing.assert_close(batch[key][i].cpu(), single[key], rtol=0, atol=1e-4)
        for key in MASKS:
            assert (batch[key][i].cpu() != single[key]).float().mean() <= mask_slack, (seed, key)


@pytest.mark.parametrize("config", [SyntheticConfig(height=64, width=128, max_disp=64),
                                    SyntheticConfig(height=96, width=160, max_disp=96, objects=(6, 9), thin_prob=0.5,
                                                    curved_prob=0.9)], ids=["small", "crowded"])
def test_batched_rendering_draws_the_scenes_of_render_stereo_pair(config):
    """On the CPU the batched renderer's geometry and masks are render_stereo_pair's bit for bit (its images, but
    for the sensor noise, to 1e-5: the next test)."""
    seeds = list(range(24))
    batch = render_stereo_pairs(seeds, config)
    assert batch["left"].shape == (24, 3, config.height, config.width) and batch["valid"].dtype == torch.bool
    for i, seed in enumerate(seeds):
        single = render_stereo_pair(seed, config)
        assert all(torch.equal(batch[key][i], single[key]) for key in GEOMETRY + MASKS), seed
    kinds = {layer.kind for seed in seeds for layer in synthetic._make_layers(torch.Generator().manual_seed(seed),
                                                                              config, paint=False)}
    assert kinds == {"background", "ground", "ellipse", "rectangle", "bar", "lattice", "polygon", "blob"}


def test_batched_images_differ_from_render_stereo_pair_only_by_the_sensor_noise(monkeypatch):
    original = synthetic._draw_camera

    def without_noise(g):  # the same draws, the noise scaled to nothing
        gain, gamma, blur, read, shot = original(g)
        return gain, gamma, blur, 0.0, 0.0

    monkeypatch.setattr(synthetic, "_draw_camera", without_noise)
    config = SyntheticConfig(height=64, width=128, max_disp=64)
    batch = render_stereo_pairs(range(16), config)
    for seed in range(16):
        single = render_stereo_pair(seed, config)
        for view in ("left", "right"):
            torch.testing.assert_close(batch[view][seed], single[view], rtol=0, atol=1e-5)


def image_statistics(images):
    """Per-channel mean, standard deviation and mean gradient magnitude of images [N, 3, H, W]."""
    rows, columns = images[..., 1:, 1:] - images[..., :-1, 1:], images[..., 1:, 1:] - images[..., 1:, :-1]
    gradient = rows.square() + columns.square()
    return torch.stack([images.mean((0, 2, 3)), images.std((0, 2, 3)), gradient.sqrt().mean((0, 2, 3))])


def test_batched_images_match_render_stereo_pair_in_distribution():
    """256 pairs with the sensor noise on: per-channel mean, standard deviation and mean gradient magnitude within
    2 % of render_stereo_pair's."""
    config = SyntheticConfig(height=48, width=96, max_disp=48)
    seeds = list(range(256))
    batch = torch.cat([render_stereo_pairs(seeds[i:i + 64], config)["left"] for i in range(0, 256, 64)])
    single = torch.stack([render_stereo_pair(seed, config)["left"] for seed in seeds])
    ours, theirs = image_statistics(batch), image_statistics(single)
    assert ((ours - theirs).abs() / theirs).max() < 0.02, (ours, theirs)
    assert not torch.equal(batch, single)  # the noise is the device's own


def test_a_batched_pair_is_fixed_by_its_seed_alone():
    config = SyntheticConfig(height=48, width=96, max_disp=48)
    alone, among = render_stereo_pairs([11], config), render_stereo_pairs([3, 11, 5], config)
    assert all(torch.equal(alone[key][0], among[key][1]) for key in alone)
    with pytest.raises(ValueError, match="seeds must name at least one pair"):
        render_stereo_pairs([], config)


def test_fused_rendering_matches_eager():
    """The compiled layers' passes (render_scenes(fused=True), the default on CUDA) render the eager pairs."""
    config = SyntheticConfig(height=32, width=64, max_disp=32)
    scenes = [draw_scene(seed, config) for seed in range(6)]
    eager, fused = render_scenes(scenes, config), render_scenes(scenes, config, fused=True)
    for key in GEOMETRY + ("left", "right"):
        torch.testing.assert_close(fused[key], eager[key], rtol=0, atol=1e-4)
    for key in MASKS:
        assert (fused[key] != eager[key]).float().mean() <= 1e-3, key
    with pytest.raises(ValueError, match=r"scene 0 was drawn with SyntheticConfig\(height=32, .*not with the config "
                                         r"SyntheticConfig\(height=48"):
        render_scenes(scenes, SyntheticConfig(height=48, width=64, max_disp=32))


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("fused", [False, True])
def test_batched_rendering_on_cuda_matches_the_cpu_scenes(fused):
    config = SyntheticConfig(height=256, width=512, max_disp=192)
    seeds = list(range(32))
    batch = render_scenes([draw_scene(seed, config) for seed in seeds], config, "cuda", fused)
    assert_same_scenes(batch, seeds, config, mask_slack=1e-4)
