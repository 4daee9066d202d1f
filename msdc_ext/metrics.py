"""Disparity metrics as the benchmarks define them.

- ``disparity_metrics``: EPE, >N px error rates, MAE and RMS (MSDC-Net Table 1, Scene Flow).
- ``KITTI2015Metrics``: D1-bg / D1-fg / D1-all, outlier counts summed over images.
- ``KITTI2012Metrics``: Out-Noc / Out-All at 2-5 px and Avg-Noc / Avg-All, averaged per image.
- ``PooledMetrics``: the above pooled over the labelled pixels of many images, with D1 and per-band figures.
- ``fill_holes``: the KITTI devkit's interpolation of sparse predictions, with their density.

Inputs are tensors or arrays ``[..., H, W]``; ``valid`` masks select the labelled pixels.
"""
import numpy as np
import torch

__all__ = ["labelled_mask", "disparity_metrics", "KITTI2015Metrics", "KITTI2012Metrics", "PooledMetrics", "fill_holes"]


def _as_tensor(x):
    return x if isinstance(x, torch.Tensor) else torch.as_tensor(np.asarray(x))


def labelled_mask(gt, max_disp=None, valid=None):
    """The pixels that count, in training and in every metric: finite ground truth > 0, below
    max_disp when given, and inside the dataset's `valid` mask when given. No host sync."""
    gt = _as_tensor(gt)
    mask = torch.isfinite(gt) & (gt > 0)
    if max_disp is not None:
        mask &= gt < max_disp
    if valid is not None:
        mask &= _as_tensor(valid) > 0
    return mask


def _errors(pred, gt, valid):
    pred, gt = _as_tensor(pred).double(), _as_tensor(gt).double()
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    valid = labelled_mask(gt) if valid is None else _as_tensor(valid).bool()
    if valid.shape != gt.shape:
        raise ValueError(f"valid must have the shape of gt {tuple(gt.shape)}, got {tuple(valid.shape)}")
    return (pred - gt).abs()[valid], gt[valid]


def beyond(error, limit):
    """error > limit, where a NaN error (a NaN prediction) counts as beyond any limit, not within it."""
    return ~(error <= limit)


def disparity_metrics(pred, gt, valid=None, thresholds=(1, 2, 3, 5)):
    """EPE (= MAE for disparities), RMS and the percentage of pixels with error > t px.

    Returns a dict of floats: ``epe``, ``mae``, ``rms``, ``bad_<t>`` (in %), ``pixels``. With no
    labelled pixel the errors are NaN and ``pixels`` is 0. A NaN prediction makes the mean errors NaN and counts as
    bad at every threshold.
    """
    error, _ = _errors(pred, gt, valid)
    n = error.numel()
    nan = float("nan")
    result = {"epe": error.mean().item() if n else nan, "rms": error.square().mean().sqrt().item() if n else nan}
    result["mae"] = result["epe"]
    for t in thresholds:
        result[f"bad_{t:g}"] = beyond(error, t).double().mean().item() * 100 if n else nan
    result["pixels"] = n
    return result


class KITTI2015Metrics:
    """D1: a pixel is an outlier when its error is > 3 px and > 5 % of the true disparity.
    Counts are summed over images, as the benchmark does; results are percentages."""

    def __init__(self):
        self.outliers = {"bg": 0, "fg": 0}
        self.pixels = {"bg": 0, "fg": 0}

    def update(self, pred, gt, valid=None, foreground=None):
        gt_t = _as_tensor(gt)
        valid_t = labelled_mask(gt_t) if valid is None else _as_tensor(valid).bool()
        fg = torch.zeros_like(valid_t) if foreground is None else _as_tensor(foreground).bool()
        for region, mask in (("bg", valid_t & ~fg), ("fg", valid_t & fg)):
            error, truth = _errors(pred, gt_t, mask)
            self.outliers[region] += int((beyond(error, 3) & beyond(error, 0.05 * truth)).sum())
            self.pixels[region] += error.numel()

    def compute(self):
        def pct(outliers, pixels):
            return 100.0 * outliers / pixels if pixels else float("nan")

        return {
            "d1_bg": pct(self.outliers["bg"], self.pixels["bg"]),
            "d1_fg": pct(self.outliers["fg"], self.pixels["fg"]),
            "d1_all": pct(sum(self.outliers.values()), sum(self.pixels.values())),
        }


class KITTI2012Metrics:
    """Out-Noc / Out-All (% of pixels with error > t) and Avg-Noc / Avg-All (mean error), each
    computed per image and then averaged over images, as the KITTI 2012 devkit does."""

    THRESHOLDS = (2, 3, 4, 5)

    def __init__(self):
        self.per_image = []

    def update(self, pred, gt_noc, gt_occ, valid_noc=None, valid_occ=None):
        """``gt_noc``: ground truth of non-occluded pixels (disp_noc); ``gt_occ``: of all pixels (disp_occ)."""
        row = {}
        for name, gt, valid in (("noc", gt_noc, valid_noc), ("all", gt_occ, valid_occ)):
            error, _ = _errors(pred, gt, valid)
            n = error.numel()
            for t in self.THRESHOLDS:
                row[f"out_{name}_{t}"] = beyond(error, t).double().mean().item() * 100 if n else float("nan")
            row[f"avg_{name}"] = error.mean().item() if n else float("nan")
        self.per_image.append(row)
        return row

    def compute(self):
        if not self.per_image:
            raise ValueError("KITTI2012Metrics.compute: no image was added with update()")
        return {key: float(np.nanmean([row[key] for row in self.per_image])) for key in self.per_image[0]}


class PooledMetrics:
    """Scene Flow's metrics pooled over every labelled pixel (0 < gt < max_disp and the image's
    valid mask) of the images added, KITTI's D1 (with D1-bg / D1-fg where foreground maps are
    given), and EPE and >3 px by ground-truth band."""

    def __init__(self, max_disp, bands=()):
        self.max_disp, self.bands = max_disp, bands
        self.pred, self.truth, self.d1, self.foreground = [], [], KITTI2015Metrics(), False

    def update(self, pred, gt, valid=None, foreground=None):
        pred, gt = _as_tensor(pred).float(), _as_tensor(gt).float()
        mask = labelled_mask(gt, self.max_disp, valid)
        self.pred.append(pred[mask])
        self.truth.append(gt[mask])
        self.d1.update(pred, gt, mask, foreground)
        self.foreground |= foreground is not None

    def compute(self):
        """{} before any image; else epe, mae, rms, bad_1/2/3/5, pixels, d1_all (d1_bg and d1_fg
        with foreground maps), and band_<lo>_<hi> = {epe, bad_3, pixels} for each band with pixels."""
        if not self.pred:
            return {}
        pred, truth = torch.cat(self.pred), torch.cat(self.truth)
        metrics = disparity_metrics(pred, truth, thresholds=(1, 2, 3, 5))
        d1 = self.d1.compute()
        metrics["d1_all"] = d1["d1_all"]
        if self.foreground:
            metrics.update(d1_bg=d1["d1_bg"], d1_fg=d1["d1_fg"])
        for lo, hi in self.bands:
            inside = (truth >= lo) & (truth < min(hi, self.max_disp))
            if inside.any():
                band = disparity_metrics(pred[inside], truth[inside], thresholds=(3,))
                metrics[f"band_{lo}_{hi}"] = {key: band[key] for key in ("epe", "bad_3", "pixels")}
        return metrics


def fill_holes(disparity, valid):
    """KITTI devkit interpolation: along each row, a run of invalid pixels between two valid ones
    takes the smaller (farther) of the two; runs at the row ends take the nearest valid value.
    Rows without a valid pixel stay 0.

    Returns ``(filled float32 [H, W], density)``, density being the fraction of valid pixels.
    """
    disparity = np.asarray(disparity, dtype=np.float32)
    valid = np.asarray(valid, dtype=bool)
    if disparity.ndim != 2 or valid.shape != disparity.shape:
        raise ValueError(f"fill_holes: disparity and valid must both be [H, W], got {disparity.shape} and "
                         f"{valid.shape}")
    filled = np.where(valid, disparity, 0).astype(np.float32)
    width = disparity.shape[1]
    columns = np.arange(width)
    for row, row_valid in zip(filled, valid):
        known = columns[row_valid]
        if known.size == 0:
            continue
        # For every pixel: index of the nearest valid pixel at or to the left / right of it.
        left = np.maximum.accumulate(np.where(row_valid, columns, -1))
        right = np.minimum.accumulate(np.where(row_valid, columns, width)[::-1])[::-1]
        holes = ~row_valid
        has_left, has_right = left >= 0, right < width
        left_value = row[np.clip(left, 0, width - 1)]
        right_value = row[np.clip(right, 0, width - 1)]
        both = holes & has_left & has_right
        row[both] = np.minimum(left_value, right_value)[both]
        row[holes & has_left & ~has_right] = left_value[holes & has_left & ~has_right]
        row[holes & ~has_left & has_right] = right_value[holes & ~has_left & has_right]
    return filled, float(valid.mean()) if valid.size else 0.0
