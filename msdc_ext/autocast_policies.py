"""Autocast policies of the msdc_ext ops: under torch.autocast each op casts and returns as its native PyTorch
formulation (msdc_ext/reference.py) does under the same autocast.

- Only floating inputs other than float64 are ever cast, as native autocast casts: float64 stays float64.
- ``concat_volume_conv3d`` is a convolution: lower precision (the autocast dtype), as ``conv3d``.
- The volumes and heads are indexing, products, means and a softmax over disparities: their inputs are taken as
  they come, mixed floating dtypes promoted to a common one. The heads return a float32 disparity for a
  float16/bfloat16 cost whatever the autocast: what ``softmax``'s float32 policy gives under CUDA autocast, but not
  under CPU autocast, where native ``softmax`` stays in bfloat16 (the one exception to the rule above).
- The stored lookups are ``grid_sample``: float32 under CPU autocast, promotion under CUDA autocast, as
  ``grid_sampler``'s policies; ``corr_lookup_on_the_fly`` is the correlation's matrix product then that sampling, so
  it returns float32 under CPU autocast and the autocast dtype under CUDA's. A lookup's disparities follow its
  levels' dtype (float32, or float64 for float64 levels).

``torch.library.register_autocast`` casts to one fixed dtype and does not accept keyword arguments, so the kernels
are registered directly.
"""
import functools

import torch
from torch import Tensor

from .ops import _accumulation_dtype

_ops = torch.ops.msdc_ext
_library = torch.library.Library("msdc_ext", "IMPL")
_AUTOCAST_KEYS = {"cpu": "AutocastCPU", "cuda": "AutocastCUDA"}


def _promote(device_type, dtypes):
    return functools.reduce(torch.promote_types, dtypes)


def _lower_precision(device_type, dtypes):
    return torch.get_autocast_dtype(device_type)


def _float32(device_type, dtypes):
    return torch.float32


def _floating(value):
    """The floating tensors of an argument, a tensor or a list of them."""
    return [t for t in (value if isinstance(value, (list, tuple)) else [value])
            if isinstance(t, Tensor) and t.is_floating_point()]


def _register(name, policies, disparity_indices=()):
    """policies: {device_type: policy(device_type, the inputs' floating dtypes) -> dtype}. Promotion casts every
    floating input to the dtype it picks, the other policies every one but float64. The arguments at
    disparity_indices take no part: they get the accumulation dtype of the levels as cast."""
    op = getattr(_ops, name).default

    def make_kernel(device_type, policy):
        autocast_key = torch._C.DispatchKeySet(getattr(torch._C.DispatchKey, _AUTOCAST_KEYS[device_type]))

        def kernel(_keyset, *args, **kwargs):
            data = [t for i, a in enumerate(args) if i not in disparity_indices for t in _floating(a)]
            if data:
                dtype = policy(device_type, [t.dtype for t in data])

                def cast(a):
                    if isinstance(a, (list, tuple)):
                        return [cast(t) for t in a]
                    if not _floating(a) or (a.dtype == torch.float64 and policy is not _promote):
                        return a
                    return a.to(dtype)

                args = [a if i in disparity_indices else cast(a) for i, a in enumerate(args)]
                if disparity_indices:
                    levels = next(t for i, a in enumerate(args) if i not in disparity_indices for t in _floating(a))
                    accumulation = _accumulation_dtype(levels.dtype)
                    args = [a.to(accumulation) if i in disparity_indices and _floating(a) else a
                            for i, a in enumerate(args)]
            with torch._C._ExcludeDispatchKeyGuard(autocast_key):
                return op(*args, **kwargs)

        return kernel

    for device_type, policy in policies.items():
        _library.impl(name, make_kernel(device_type, policy), _AUTOCAST_KEYS[device_type], with_keyset=True)


for _name in ("cost_volume", "gwc_volume", "soft_argmin", "upsample_soft_argmin"):
    _register(_name, {"cpu": _promote, "cuda": _promote})
_register("concat_volume_conv3d", {"cpu": _lower_precision, "cuda": _lower_precision})
_register("corr_pyramid_lookup", {"cpu": _float32, "cuda": _promote}, disparity_indices=(1,))
_register("corr_lookup_on_the_fly", {"cpu": _float32, "cuda": _lower_precision}, disparity_indices=(2,))
_register("volume_pyramid_lookup", {"cpu": _float32, "cuda": _promote}, disparity_indices=(1, 4))
