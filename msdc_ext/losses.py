"""The MSDC-Net training loss (equation 2-3 of the paper)."""
import torch

from .metrics import labelled_mask

__all__ = ["msdc_smooth_l1"]


def msdc_smooth_l1(pred, gt, max_disp, valid=None, critical=3.0):
    """Mean over labelled pixels of x^2 / 3 if |x| < 3 else |x|, x = gt - pred.

    Continuous at the critical point (both branches give 3). Computed without a host sync (no
    boolean indexing). With no labelled pixel it is a zero that still depends on `pred`, so every
    rank of a DDP step runs the same backward.
    """
    if pred.shape != gt.shape:
        raise ValueError(f"pred and gt must have the same shape, got {tuple(pred.shape)} and {tuple(gt.shape)}")
    mask = labelled_mask(gt, max_disp, valid)
    error = torch.where(mask, gt - pred.float(), 0.0).abs()
    per_pixel = torch.where(error < critical, error.square() / critical, error)
    return per_pixel.sum() / mask.sum().clamp(min=1)
