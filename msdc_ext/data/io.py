"""Readers and writers for the disparity formats of Scene Flow, KITTI and Middlebury.

Every reader raises an error that names the file when it is missing or corrupt.
"""
import contextlib
import os
import re
import sys
import tempfile
import threading

import numpy as np
import torch

__all__ = [
    "write_atomically", "writable_folder",
    "read_pfm", "write_pfm", "read_kitti_disparity", "write_kitti_disparity", "read_middlebury_disparity",
    "read_kitti_object_map", "read_image", "image_tensor", "write_npy", "colorize_disparity", "colorize_error",
    "write_png",
]

_KITTI_SCALE = 256.0


def write_atomically(path, write, suffix=""):
    """`write(temporary_path)` into the same folder, then a rename over `path`: a crash mid-write
    leaves the previous file intact, and a reader never sees half a file. `suffix` ends the
    temporary name, for writers that add their own extension (np.savez's .npz)."""
    temporary = f"{path}.{os.getpid()}.tmp{suffix}"
    try:
        write(temporary)
        os.replace(temporary, path)
    except BaseException:  # a failed write, a failed check or a stop leaves no temporary behind
        if os.path.exists(temporary):
            os.remove(temporary)
        raise


def writable_folder(path, name):
    """Creates the folder `path` if it is missing and checks that a file can be written in it, so that
    a command fails before its work, not after; an OSError names `name` (the flag) and the folder."""
    try:
        os.makedirs(path, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as error:
        raise OSError(f"{name} {path}: cannot write a file there ({error.strerror or error})") from None
    return path


def _cv2():
    import cv2  # imported lazily: only the image readers need OpenCV

    return cv2


_stderr_lock = threading.Lock()  # fd 2 is the process's: one thread at a time swaps it


@contextlib.contextmanager
def _quiet_stderr():
    """File descriptor 2 silenced: libpng and libjpeg print their own complaint about a damaged file
    there before OpenCV returns None, and the caller raises the error that names the file."""
    with _stderr_lock:
        sys.stderr.flush()
        saved = os.dup(2)
        try:
            with open(os.devnull, "w") as devnull:
                os.dup2(devnull.fileno(), 2)
            yield
        finally:
            os.dup2(saved, 2)
            os.close(saved)


def _imread(path):
    """cv2.imread(path, IMREAD_UNCHANGED) of an existing file, without the decoders' messages: None
    when the file cannot be decoded."""
    _require_file(path)
    cv2 = _cv2()
    with _quiet_stderr():
        return cv2.imread(path, cv2.IMREAD_UNCHANGED)


def _require_file(path):
    if os.path.isdir(path):
        raise IsADirectoryError(f"{path} is a folder, not a file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"no such file: {path}")


def read_pfm(path):
    """Read a PFM file: ``PF`` (3 channels) or ``Pf`` (1 channel) header, width and height, then a
    scale whose sign gives the byte order (negative = little-endian), then rows bottom to top.

    Returns float32 ``[H, W]`` or ``[H, W, 3]``, top row first.
    """
    _require_file(path)
    with open(path, "rb") as f:
        try:
            kind = f.readline().strip()
            dims = f.readline().decode("ascii")
            scale = float(f.readline().decode("ascii").strip())
        except (UnicodeDecodeError, ValueError) as error:
            raise ValueError(f"{path}: not a PFM file ({error})") from None
        if kind not in (b"PF", b"Pf"):
            raise ValueError(f"{path}: not a PFM file (header {kind[:8]!r}, expected b'PF' or b'Pf')")
        match = re.fullmatch(r"\s*(\d+)\s+(\d+)\s*", dims)
        if not match:
            raise ValueError(f"{path}: bad PFM dimensions line {dims!r}")
        width, height = int(match.group(1)), int(match.group(2))
        channels = 3 if kind == b"PF" else 1
        expected = width * height * channels
        raw = f.read(4 * expected)
    if len(raw) < 4 * expected:
        raise ValueError(f"{path}: truncated PFM, {len(raw) // 4} of {expected} values")
    data = np.frombuffer(raw, dtype="<f4" if scale < 0 else ">f4")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.ascontiguousarray(np.flipud(data.reshape(shape))).astype(np.float32)


def write_pfm(path, array):
    """Write a float32 ``[H, W]`` or ``[H, W, 3]`` array as little-endian PFM (scale -1)."""
    array = np.asarray(array, dtype=np.float32)
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] != 3):
        raise ValueError(f"write_pfm: array must be [H, W] or [H, W, 3], got shape {array.shape}")
    kind = b"PF" if array.ndim == 3 else b"Pf"
    height, width = array.shape[:2]
    with open(path, "wb") as f:
        f.write(kind + b"\n" + f"{width} {height}\n".encode() + b"-1\n")
        f.write(np.flipud(array).astype("<f4").tobytes())


def read_kitti_disparity(path):
    """Read a KITTI disparity PNG (uint16, disparity * 256, 0 = no ground truth).

    Returns ``(disparity float32 [H, W], valid bool [H, W])``; invalid pixels hold 0.
    """
    image = _imread(path)
    if image is None:
        raise ValueError(f"{path}: not a readable PNG")
    if image.dtype != np.uint16 or image.ndim != 2:
        raise ValueError(f"{path}: a KITTI disparity map is a 1-channel uint16 PNG, got {image.dtype} {image.shape}")
    valid = image > 0
    return image.astype(np.float32) / _KITTI_SCALE, valid


def write_kitti_disparity(path, disparity, valid=None):
    """Write a KITTI submission PNG. Valid pixels are stored as max(1, round(d * 256)) so that a
    valid 0 px disparity is not read back as missing, and at most 65535 (255.996 px, the format's largest);
    pixels outside ``valid`` and non-finite ones are stored as 0."""
    disparity = np.asarray(disparity, dtype=np.float64)
    if disparity.ndim != 2:
        raise ValueError(f"write_kitti_disparity: disparity must be [H, W], got shape {disparity.shape}")
    valid = np.isfinite(disparity) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(disparity))
    encoded = np.clip(np.round(np.where(valid, disparity, 0) * _KITTI_SCALE), 1, 65535)
    encoded = np.where(valid, encoded, 0).astype(np.uint16)
    if not _cv2().imwrite(path, encoded):
        raise OSError(f"could not write {path}")


def read_middlebury_disparity(path):
    """Read a Middlebury ``disp0.pfm``: inf marks pixels without ground truth.

    Returns ``(disparity float32 [H, W], valid bool [H, W])``; invalid pixels hold 0.
    """
    disparity = read_pfm(path)
    if disparity.ndim != 2:
        raise ValueError(f"{path}: a disparity PFM has one channel (Pf), got shape {disparity.shape}")
    valid = np.isfinite(disparity)
    return np.where(valid, disparity, 0).astype(np.float32), valid


def read_image(path):
    """Read an image as float32 RGB ``[H, W, 3]`` in [0, 1] (8- or 16-bit, grey or colour)."""
    image = _imread(path)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    if image.dtype not in (np.uint8, np.uint16):  # a float image has no range that its type fixes
        raise ValueError(f"{path}: a {image.dtype} image; expected an 8- or 16-bit one")
    cv2 = _cv2()
    scale = 65535.0 if image.dtype == np.uint16 else 255.0
    if image.ndim == 2:
        image = cv2.cvtColor(image, cv2.COLOR_GRAY2RGB)
    elif image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_BGRA2RGB)
    else:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    return image.astype(np.float32) / scale


def image_tensor(image):
    """An RGB image [H, W, 3] (uint8, uint16, or float in [0, 1]) as a float32 tensor [3, H, W] in [0, 1]."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"image must be [H, W, 3] RGB, got shape {image.shape}")
    if image.dtype == np.uint8:
        image = image.astype(np.float32) / 255.0
    elif image.dtype == np.uint16:
        image = image.astype(np.float32) / 65535.0
    return torch.from_numpy(np.ascontiguousarray(image, dtype=np.float32)).permute(2, 0, 1).contiguous()


def read_kitti_object_map(path):
    """KITTI 2015 ``obj_map`` PNG: non-zero where a foreground object (car) is. Returns bool [H, W]."""
    image = _imread(path)
    if image is None:
        raise ValueError(f"{path}: not a readable image")
    if image.ndim != 2:
        raise ValueError(f"{path}: an object map has one channel, got shape {image.shape}")
    return image > 0


def write_npy(path, disparity):
    """Save a disparity map as a float32 ``.npy``."""
    np.save(path, np.asarray(disparity, dtype=np.float32))


def colorize_disparity(disparity, max_disp=None, valid=None, legend=False):
    """BGR uint8 image of a disparity map (OpenCV's turbo colormap: near = red); invalid = black.
    With `legend`, the scale in px is drawn in a strip below the map."""
    cv2 = _cv2()
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.isfinite(disparity) if valid is None else (np.asarray(valid, dtype=bool) & np.isfinite(disparity))
    top = max_disp if max_disp is not None else (float(disparity[valid].max()) if valid.any() else 1.0)
    scaled = np.clip(np.where(valid, disparity, 0) / max(top, 1e-6) * 255, 0, 255).astype(np.uint8)
    image = cv2.applyColorMap(scaled, cv2.COLORMAP_TURBO)
    image[~valid] = 0
    return _add_colour_bar(image, cv2.COLORMAP_TURBO, top, "disparity (px)", None) if legend else image


def colorize_error(pred, gt, valid, max_error=5.0, legend=False):
    """BGR uint8 error map: |pred - gt| on OpenCV's jet colormap, saturating at ``max_error`` px
    (blue = exact, red = >= max_error); pixels without ground truth are black. With `legend`,
    the scale is drawn in a strip below the map."""
    cv2 = _cv2()
    valid = np.asarray(valid, dtype=bool)
    error = np.abs(np.asarray(pred, np.float32) - np.where(valid, np.asarray(gt, np.float32), 0))
    scaled = np.clip(error / max_error * 255, 0, 255).astype(np.uint8)
    image = cv2.applyColorMap(scaled, cv2.COLORMAP_JET)
    image[~valid] = 0
    if not legend:
        return image
    return _add_colour_bar(image, cv2.COLORMAP_JET, max_error, f"|error| (px), {max_error:g} and more saturate",
                           "black = no ground truth")


def _add_colour_bar(image_bgr, colormap, top, label, note):
    """The image with a strip below it: the colormap from 0 to `top` with ticks, `label` and `note`."""
    cv2 = _cv2()
    width = image_bgr.shape[1]
    margin, bar_height, strip_height = 10, 14, 52
    strip = np.zeros((strip_height, width, 3), np.uint8)
    ramp = np.linspace(0, 255, max(1, width - 2 * margin)).astype(np.uint8)[None, :]
    strip[6: 6 + bar_height, margin: width - margin] = cv2.applyColorMap(np.repeat(ramp, bar_height, 0), colormap)
    font, scale, white = cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 255)
    ticks = 5
    for i in range(ticks + 1):
        x = margin + round(i * (width - 2 * margin - 1) / ticks)
        text = f"{top * i / ticks:g}"
        size = cv2.getTextSize(text, font, scale, 1)[0][0]
        cv2.putText(strip, text, (min(max(0, x - size // 2), width - size), 34), font, scale, white, 1, cv2.LINE_AA)
    cv2.putText(strip, f"{label}; {note}" if note else label, (margin, 48), font, scale, white, 1, cv2.LINE_AA)
    return np.concatenate([image_bgr, strip], axis=0)


def write_png(path, image_bgr):
    if not _cv2().imwrite(str(path), image_bgr):
        raise OSError(f"could not write {path}")
