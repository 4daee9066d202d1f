"""concat_volume_conv3d against the volume + conv3d it replaces: forward and forward + backward ms,
peak memory, and TFLOP/s counted as the conv3d's (2 * F * 2C * 27 * D_out * H_out * W_out * B per pass),
at MSDC-Net's stem shape and GwcNet's concat branch, in float32 and bfloat16.

    python benchmarks/bench_concat_conv.py --json concat_conv.json              # on a GPU
    python benchmarks/bench_concat_conv.py --device cpu --small --dtypes float32
    python benchmarks/bench_concat_conv.py --profile     # and each path's kernels, by GPU time
"""
import argparse
import json
import time

import torch
import torch.nn.functional as F

import msdc_ext
from msdc_ext.arguments import POSITIVE_INT
from msdc_ext.benchmark import median_call_ms, synchronize, top_kernels

# name: (B, C, H, W, F, D): features [B, C, H, W] at 1/4 resolution, F output channels, D = max_disp / 4
SHAPES = {"msdcnet B8 C32 D48 64x128 F32": (8, 32, 64, 128, 32, 48),
          "gwcnet-concat B8 C12 D48 64x128 F32": (8, 12, 64, 128, 32, 48)}
SMALL = {"small B2 C8 D12 16x32 F8": (2, 8, 16, 32, 8, 12)}


def _peak_mb(fn, device):
    if device.type != "cuda":
        return None
    torch.cuda.synchronize(device)
    base = torch.cuda.memory_allocated(device)
    torch.cuda.reset_peak_memory_stats(device)
    fn()
    torch.cuda.synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - base) / 2**20


def inputs(shape, dtype, device):
    B, C, H, W, Fo, D = shape
    left = torch.randn(B, C, H, W, device=device, dtype=dtype, requires_grad=True)
    right = torch.randn_like(left, requires_grad=True)
    weight = (0.05 * torch.randn(Fo, 2 * C, 3, 3, 3, device=device, dtype=dtype)).requires_grad_(True)
    grad = torch.randn(B, Fo, D, H, W, device=device, dtype=dtype)
    return left, right, weight, grad


def paths(left, right, weight, grad, D):
    """{path: (forward, forward + backward)}: the fused op, and the volume + conv3d it replaces."""
    forwards = {"concat_volume_conv3d": lambda: msdc_ext.concat_volume_conv3d(left, right, weight, D),
                "cost_volume + conv3d": lambda: F.conv3d(msdc_ext.cost_volume(left, right, D), weight, padding=1)}
    return {path: (forward, lambda forward=forward: torch.autograd.grad(forward(), (left, right, weight), grad))
            for path, forward in forwards.items()}


def measure(name, shape, dtype, device, repeats):
    B, C, H, W, Fo, D = shape
    flops = 2 * Fo * 2 * C * 27 * D * H * W * B
    rows = []
    for path, (forward, forward_backward) in paths(*inputs(shape, dtype, device), D).items():
        with torch.no_grad():
            forward_ms = median_call_ms(forward, device, repeats)
        both_ms = median_call_ms(forward_backward, device, repeats)
        peak = _peak_mb(forward_backward, device)
        rows.append({"shape": name, "dtype": str(dtype).split(".")[-1], "path": path, "fwd_ms": forward_ms,
                     "fwd_bwd_ms": both_ms, "peak_extra_mb": peak, "fwd_tflops": flops / forward_ms / 1e9,
                     "fwd_bwd_tflops": 3 * flops / both_ms / 1e9})
    rows[0]["speedup_fwd_bwd"] = rows[1]["fwd_bwd_ms"] / rows[0]["fwd_bwd_ms"]
    if rows[0]["peak_extra_mb"] is not None:
        rows[0]["memory_ratio"] = rows[0]["peak_extra_mb"] / rows[1]["peak_extra_mb"]
    return rows


def kernels(shape, dtype, device):
    """{path: its kernels by GPU time, per forward + backward call (the mean of 4, after 2 untimed ones)}."""
    activities = [torch.profiler.ProfilerActivity.CPU, torch.profiler.ProfilerActivity.CUDA]
    found = {}
    for path, (_, forward_backward) in paths(*inputs(shape, dtype, device), shape[5]).items():
        for _ in range(2):
            forward_backward()
        with torch.profiler.profile(activities=activities) as prof:
            for _ in range(4):
                forward_backward()
            synchronize(device)
        found[path] = [dict(k, ms=k["ms"] / 4, launches=k["launches"] // 4) for k in top_kernels(prof, 12)]
    return found


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtypes", nargs="*", default=["bfloat16", "float32"])
    parser.add_argument("--repeats", type=POSITIVE_INT, default=20)
    parser.add_argument("--small", action="store_true", help="one small shape (a CPU check)")
    parser.add_argument("--profile", action="store_true", help="each path's kernels by GPU time (CUDA only)")
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.profile and args.device == "cpu":
        parser.error("--profile lists CUDA kernels: it needs --device cuda")
    device = torch.device(args.device)
    torch.backends.cudnn.benchmark = True
    env = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "torch": torch.__version__, "cuda": torch.version.cuda, "date": time.strftime("%Y-%m-%d")}
    rows = []

    def save(rows):
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"env": env, "results": rows}, f, indent=1)

    print(f"# {env}")
    print(f"{'shape':<38}{'dtype':<10}{'path':<24}{'fwd ms':>9}{'f+b ms':>9}{'f+b TF/s':>10}{'peak MB':>9}")
    for dtype in args.dtypes:
        for name, shape in (SMALL if args.small else SHAPES).items():
            for row in measure(name, shape, getattr(torch, dtype), device, args.repeats):
                rows.append(row)
                peak = "-" if row["peak_extra_mb"] is None else f"{row['peak_extra_mb']:.0f}"
                print(f"{row['shape']:<38}{row['dtype']:<10}{row['path']:<24}{row['fwd_ms']:>9.3f}"
                      f"{row['fwd_bwd_ms']:>9.3f}{row['fwd_bwd_tflops']:>10.1f}{peak:>9}", flush=True)
            save(rows)
    if args.profile:  # after every timing: the profiler slows the calls that follow it
        for dtype in args.dtypes:
            for name, shape in (SMALL if args.small else SHAPES).items():
                for path, found in kernels(shape, getattr(torch, dtype), device).items():
                    for row in rows:
                        if (row["shape"], row["dtype"], row["path"]) == (name, dtype, path):
                            row["top_kernels_per_call"] = found
                    print(f"# {name} {dtype} {path}: kernels of one forward + backward")
                    for kernel in found:
                        print(f"    {kernel['ms']:8.3f} ms {kernel['launches']:3d}x  {kernel['kernel'][:100]}")
        save(rows)


if __name__ == "__main__":
    main()
