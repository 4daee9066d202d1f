import numpy as np
import pytest

from msdc_ext.data import io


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
