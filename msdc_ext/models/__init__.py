"""Stereo networks built on the msdc_ext ops."""
from .msdcnet import (
    RECOVERIES,
    MSDCNet,
    check_image_pair,
    check_max_disp,
    count_parameters,
    crop_to,
    cubic_upsample_soft_argmin,
    cubic_upsampling_matrix,
    msdcnet_compact,
    msdcnet_small,
    pad_to_multiple,
)

__all__ = ["MSDCNet", "msdcnet_small", "msdcnet_compact", "count_parameters", "pad_to_multiple", "crop_to",
           "check_image_pair", "check_max_disp", "RECOVERIES", "cubic_upsample_soft_argmin", "cubic_upsampling_matrix"]
