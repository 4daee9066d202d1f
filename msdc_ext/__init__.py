"""msdc_ext: fused stereo-matching ops for PyTorch and the MSDC-Net model built on them."""
import torch  # noqa: F401  (loads libc10 and libtorch, which _C links against)

try:
    from . import _C  # noqa: F401  (loading the library registers the ops with torch.library)
except ImportError as error:  # pragma: no cover - only hit on a broken install
    raise ImportError(
        "msdc_ext._C is not built. Install with `pip install --no-build-isolation -e .` "
        f"against the torch you use ({error})"
    ) from error

from .ops import (  # noqa: E402
    CombinedGeoEncodingLookup,
    CostVolume,
    GwcVolume,
    SoftArgmin,
    UpsampleSoftArgmin,
    concat_volume_conv3d,
    corr_lookup_on_the_fly,
    corr_pyramid_1d,
    corr_pyramid_lookup,
    correlation_volume,
    cost_volume,
    feature_pyramid_1d,
    gwc_volume,
    soft_argmin,
    upsample_soft_argmin,
    volume_pyramid_1d,
    volume_pyramid_lookup,
)

__all__ = ["cost_volume", "gwc_volume", "correlation_volume", "soft_argmin", "upsample_soft_argmin",
           "concat_volume_conv3d", "corr_pyramid_1d", "feature_pyramid_1d", "corr_pyramid_lookup",
           "corr_lookup_on_the_fly", "volume_pyramid_1d", "volume_pyramid_lookup", "CombinedGeoEncodingLookup",
           "CostVolume", "GwcVolume", "SoftArgmin", "UpsampleSoftArgmin"]
__version__ = "0.1.0"
