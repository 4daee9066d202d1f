"""Where and in what precision the model runs: device strings and the mixed-precision modes shared by
training, evaluation, prediction and the benchmarks."""
import contextlib
import re

import torch

__all__ = ["AMP_MODES", "resolve_device", "resolve_amp", "autocast_dtype", "autocast", "Autocast", "progress_bar",
           "upload"]

# "auto" is bf16 on CUDA for training and fp16 for inference, and none (fp32) on the CPU. bf16's 8-bit
# exponent (fp32's range) suits training; a trained network's disparities in fp16, with 3 more mantissa bits,
# keep closer to fp32's (bench --inference gives each path's difference). On the CPU, oneDNN's bf16 conv3d weight
# gradient differs between identical calls and is often NaN, which stops a short training run
# about one time in three (benchmarks/cpu_training_stability.py --kernel), and a bf16 or fp16
# forward of the paper network takes many times fp32's: only the benchmarks may ask for them there.
AMP_MODES = ("auto", "bf16", "fp16", "none")


def resolve_device(name=""):
    """A torch.device from "cpu", "cuda" or "cuda:N" ("" picks cuda when available). Anything else,
    or CUDA where this torch has none, is a ValueError that says which."""
    if not name:
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if not isinstance(name, str) or not re.fullmatch(r"cpu|cuda(:\d+)?", name):
        raise ValueError(f"device must be cpu, cuda or cuda:N, got {name!r}")
    device = torch.device(name)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            build = "this torch is a CPU-only build" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"device {name!r} was asked for, but {build} (torch {torch.__version__}); "
                             "use --device cpu")
        if device.index is not None and device.index >= torch.cuda.device_count():
            raise ValueError(f"device {name!r} does not exist: {torch.cuda.device_count()} CUDA device(s) are visible")
    return device


def resolve_amp(amp, device, measure_cpu_half=False, inference=False):
    """The concrete mode for `device`: "auto" becomes "bf16" on CUDA ("fp16" for `inference`) and "none"
    elsewhere. bf16 and fp16 on the CPU are refused (they are there for the benchmarks alone:
    `measure_cpu_half`)."""
    if amp not in AMP_MODES:
        raise ValueError(f"amp must be one of {', '.join(AMP_MODES)}, got {amp!r}")
    on_cuda = torch.device(device).type == "cuda"
    if amp == "auto":
        return ("fp16" if inference else "bf16") if on_cuda else "none"
    if amp in ("bf16", "fp16") and not on_cuda and not measure_cpu_half:
        raise ValueError(f"--amp {amp} on the CPU: PyTorch's CPU {amp} is many times slower than fp32 here, and "
                         "neither reproducible nor stable; use --amp none or auto (fp32 on the CPU)")
    return amp


def autocast_dtype(amp):
    """torch.bfloat16, torch.float16 or None (fp32) for a resolved mode."""
    dtypes = {"bf16": torch.bfloat16, "fp16": torch.float16, "none": None}
    if amp not in dtypes:
        raise ValueError(f"amp must be a resolved mode, one of {', '.join(dtypes)}, got {amp!r}")
    return dtypes[amp]


def autocast(device, amp):
    """torch.autocast for a resolved mode, or a no-op context for "none"."""
    dtype = autocast_dtype(amp)
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(torch.device(device).type, dtype=dtype)


class Autocast(torch.nn.Module):
    """`module` under autocast(device, amp) inside its own forward: what torch.compile should compile. With the
    autocast around a compiled call instead, a graph compiled under one dtype can be served under another: Dynamo
    does not guard the ambient autocast dtype, and torch 2.11's AOTAutograd cache keys only whether autocast is on.
    Attributes that are not the wrapper's are the module's (max_disp, ...)."""

    def __init__(self, module, device, amp):
        super().__init__()
        self.module, self.device_type, self.amp = module, torch.device(device).type, amp

    def forward(self, *args, **kwargs):
        with autocast(self.device_type, self.amp):
            return self.module(*args, **kwargs)

    def __getattr__(self, name):
        try:
            return super().__getattr__(name)
        except AttributeError:
            return getattr(super().__getattr__("module"), name)


def upload(tensor, device):
    """A CPU tensor on `device`. On a GPU the copy goes from pinned memory without blocking, so that it waits for
    none of the work queued there and the CPU can prepare the next batch while the GPU trains on this one."""
    device = torch.device(device)
    if device.type != "cuda":
        return tensor.to(device)
    return tensor.pin_memory().to(device, non_blocking=True)


def progress_bar(total, desc, initial=0):
    """A tqdm bar (it is an optional dependency: the [train] extra), or None without it."""
    try:
        from tqdm import tqdm
    except ImportError:
        return None
    return tqdm(total=total, initial=initial, desc=desc, dynamic_ncols=True)
