"""Where one MSDC-Net training step goes: the paper model at B8, 256x512, D192, bf16 by default.

For each of bench_train.py's configurations asked for (default: (d), the compiled model, and (k), (d) with
the fused stem, channels_last_3d and fused Adam) it profiles two steps with torch.profiler, lists the
kernels that take the most time, and sums the GPU kernel time by layer kind: 2D conv, 3D conv, 3D transposed conv,
BN/ReLU and the residual adds, the fused msdc_ext ops, the optimizer, and the rest. A kernel is
charged to the nearest enclosing operator that names a kind; Inductor's fused Triton kernels
(BN, ReLU, adds) count as BN/ReLU. It also reports the step time, the model's TFLOP/s by
torch.utils.flop_counter and the peak memory.

Then, for every distinct 3D conv of the model, the conv alone (forward, and forward + backward)
in the default and the channels_last_3d layout, against a bf16 matrix product of the same implicit-GEMM
size (M = output positions, N = output channels, K = input channels x 27), timed with torch.matmul in the
same run: the card's practical ceiling for that layer.

    python benchmarks/profile_step.py --json $OUT/profile.json            # configs d and k, on a GPU
    python benchmarks/profile_step.py --small --device cpu --configs b    # the logic, on a CPU
"""
import argparse
import collections
import json
import math
import statistics
import time

import torch
import torch.nn.functional as F
from torch.profiler import ProfilerActivity, profile
from torch.utils.flop_counter import FlopCounterMode

from msdc_ext.arguments import POSITIVE_INT
from msdc_ext.benchmark import (
    STEP_CONFIGS,
    median_call_ms,
    step_arguments,
    synchronize,
    timed_runs,
    top_kernels,
    training_step,
)
from msdc_ext.models import MSDCNet, msdcnet_small
from msdc_ext.train import train_step

KINDS = ("2D conv", "3D conv", "3D transposed conv", "BN/ReLU/adds", "fused ops", "optimizer", "other")
_ELEMENTWISE = ("batch_norm", "relu", "threshold_backward", "aten::add", "aten::cat", "hardtanh")


def _conv_kind(event, transposed_arg):
    shapes = event.input_shapes
    dims = len(shapes[0]) if shapes and shapes[0] else 0
    concrete = getattr(event, "concrete_inputs", None) or []
    transposed = len(concrete) > transposed_arg and concrete[transposed_arg] is True
    if dims == 4:
        return "2D conv"
    return "3D transposed conv" if transposed else "3D conv"


def classify(event):
    """The kind an operator's kernels belong to, from it or its nearest classifiable ancestor."""
    node = event
    while node is not None:
        name = node.name
        if name.startswith("msdc_ext::"):
            return "fused ops"
        if name.startswith("Optimizer.") or "Adam" in name or name.startswith("aten::_foreach") \
                or name == "aten::_fused_adam_":
            return "optimizer"
        if name == "aten::convolution_backward":  # (grad, input, weight, bias_sizes, stride, ..., transposed, ...)
            return _conv_kind(node, 7)
        if name in ("aten::convolution", "aten::_convolution"):  # (input, weight, bias, stride, ..., transposed, ...)
            return _conv_kind(node, 6)
        if any(key in name for key in _ELEMENTWISE):
            return "BN/ReLU/adds"
        node = node.cpu_parent
    return "other"


def kernel_time_by_kind(prof, device_type):
    """{kind: ms} summed over the profile, and the total."""
    totals = collections.Counter()
    for event in prof.events():
        if device_type == "cuda":
            kernels = getattr(event, "kernels", None) or []
            for kernel in kernels:
                kind = "BN/ReLU/adds" if kernel.name.startswith("triton_") and classify(event) == "other" \
                    else classify(event)
                totals[kind] += kernel.duration / 1e3  # us -> ms
        elif event.self_cpu_time_total > 0 and event.device_type == torch.autograd.DeviceType.CPU:
            totals[classify(event)] += event.self_cpu_time_total / 1e3
    return {kind: totals.get(kind, 0.0) for kind in KINDS}


def step_flops(model, left, right, max_disp, amp):
    gt = torch.rand(left.shape[0], *left.shape[-2:], device=left.device) * (max_disp - 1)
    optimizer = torch.optim.SGD(model.parameters(), lr=0.0)  # counts forward + backward, no update
    with FlopCounterMode(display=False) as counter:
        train_step(model, model.parameters(), optimizer, None, left, right, gt, None, max_disp, amp)
    return counter.get_total_flops()


def profile_config(name, options, device, batch, height, width, max_disp, steps, warmup, small):
    """One of STEP_CONFIGS' training steps: its time, and the GPU time of two profiled steps by layer kind."""
    step, _ = training_step(device, batch, height, width, max_disp, small=small, **options)
    started = time.perf_counter()
    step()  # the first step compiles
    synchronize(device)
    warmup_s = time.perf_counter() - started
    times = timed_runs(step, device, steps, warmup - 1)
    activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
    with profile(activities=activities, record_shapes=True) as prof:
        for _ in range(2):
            step()
        synchronize(device)
    by_kind = {kind: ms / 2 for kind, ms in kernel_time_by_kind(prof, device.type).items()}
    result = {"config": name, "options": options, "step_ms": 1e3 * statistics.median(times), "compile_s": warmup_s,
              "kernel_ms_by_kind": by_kind, "kernel_ms_total": sum(by_kind.values())}
    if device.type == "cuda":
        result["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
        result["top_kernels_per_step"] = [dict(k, ms=k["ms"] / 2, launches=k["launches"] // 2)
                                          for k in top_kernels(prof, 25)]
    return result


def conv3d_against_gemm(model, left, right, dtype, repeats):
    """Each distinct Conv3d / ConvTranspose3d input shape of one forward: conv ms and TFLOP/s,
    forward and forward + backward, next to a matmul of the same implicit-GEMM size."""
    seen, layers = set(), []

    def record(module, inputs, output):
        key = (type(module).__name__, tuple(inputs[0].shape), module.in_channels, module.out_channels,
               module.stride, tuple(output.shape))  # the arguments of _time_conv3d
        if key not in seen:
            seen.add(key)
            layers.append((module, key))

    hooks = [m.register_forward_hook(record) for m in model.modules()
             if isinstance(m, (torch.nn.Conv3d, torch.nn.ConvTranspose3d))]
    with torch.no_grad():
        model(left, right)
    for hook in hooks:
        hook.remove()
    return [_time_conv3d(module, *key, dtype, repeats) for module, key in layers]


def _time_conv3d(module, kind, in_shape, c_in, c_out, stride, out_shape, dtype, repeats):
    device = module.weight.device
    weight = module.weight.detach().to(dtype).requires_grad_()
    x = torch.randn(in_shape, device=device, dtype=dtype, requires_grad=True)
    transposed = kind == "ConvTranspose3d"
    if transposed:
        def conv():
            return F.conv_transpose3d(x, weight, None, stride, 1, output_padding=1)
    else:
        def conv():
            return F.conv3d(x, weight, None, stride, 1)
    grad = torch.randn(out_shape, device=device, dtype=dtype)
    # the forward's implicit GEMM: a row per output position, K = input channels x 27 (a transposed
    # conv is a conv's data gradient, so its rows are its input positions)
    positions = in_shape[0] * math.prod(in_shape[2:]) if transposed else out_shape[0] * math.prod(out_shape[2:])
    M, N, K = positions, c_in if transposed else c_out, 27 * (c_out if transposed else c_in)
    flops = 2 * M * N * K
    a = torch.randn(M, K, device=device, dtype=dtype)
    b = torch.randn(K, N, device=device, dtype=dtype)
    forward_ms = median_call_ms(conv, device, repeats)
    both_ms = median_call_ms(lambda: torch.autograd.grad(conv(), (x, weight), grad), device, repeats)
    x, weight, grad = (t.to(memory_format=torch.channels_last_3d) for t in (x.detach(), weight.detach(), grad))
    x.requires_grad_(), weight.requires_grad_()
    channels_last_ms = median_call_ms(lambda: torch.autograd.grad(conv(), (x, weight), grad), device, repeats)
    gemm_ms = median_call_ms(lambda: a @ b, device, repeats)
    return {"kind": kind, "input": list(in_shape), "output": list(out_shape), "gemm_mnk": [M, N, K],
            "forward_ms": forward_ms, "forward_tflops": flops / forward_ms / 1e9,
            "fwd_bwd_ms": both_ms, "fwd_bwd_tflops": 3 * flops / both_ms / 1e9,
            "fwd_bwd_channels_last_ms": channels_last_ms,
            "gemm_ms": gemm_ms, "gemm_tflops": flops / gemm_ms / 1e9,
            "forward_over_gemm": forward_ms / gemm_ms, "fwd_bwd_over_3_gemms": both_ms / (3 * gemm_ms)}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    step_arguments(parser)
    parser.add_argument("--configs", default="dk", help="which of bench_train.py's configs a-m to profile (not j)")
    parser.add_argument("--warmup", type=POSITIVE_INT, default=3, help="untimed steps first (at least 1: it compiles)")
    parser.add_argument("--repeats", type=POSITIVE_INT, default=20, help="timed runs of each 3D conv and GEMM")
    parser.add_argument("--small", action="store_true", help="the small test network at 64x128, D32 (CPU check)")
    parser.add_argument("--json")
    args = parser.parse_args()
    device = torch.device(args.device)
    torch.backends.cudnn.benchmark = True
    max_disp = 32 if args.small else 192
    if args.small:
        args.batch, args.height, args.width = min(args.batch, 2), 64, 128

    def new_model():
        torch.manual_seed(0)
        return (msdcnet_small if args.small else MSDCNet)(max_disp=max_disp).to(device).train()

    configs = [(name, label, options) for name, label, options in STEP_CONFIGS if name in args.configs]
    known = "".join(n for n, *_ in STEP_CONFIGS if n != "j")
    if not configs or set(args.configs) - set(known):
        parser.error(f"--configs must name some of {known}, got {args.configs!r}")
    amp = configs[0][2]["amp"]  # the FLOP count and the conv timings use the first config's precision
    env = {"device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
           "torch": torch.__version__, "cuda": torch.version.cuda, "date": time.strftime("%Y-%m-%d"),
           "batch": args.batch, "size": [args.height, args.width], "max_disp": max_disp}
    report = {"env": env, "configs": [], "conv3d": []}

    def save():
        if args.json:
            with open(args.json, "w") as f:
                json.dump(report, f, indent=1)

    left = torch.rand(args.batch, 3, args.height, args.width, device=device)
    right = torch.rand_like(left)
    report["flops_per_step"] = step_flops(new_model(), left, right, max_disp, amp)
    print(f"# {env}\n# model FLOP per step (fwd + bwd): {report['flops_per_step'] / 1e12:.3f} T", flush=True)
    for name, label, options in configs:
        row = profile_config(name, options, device, args.batch, args.height, args.width, max_disp, args.steps,
                             args.warmup, args.small)
        row["label"] = label
        row["model_tflops"] = report["flops_per_step"] / row["step_ms"] / 1e9
        report["configs"].append(row)
        save()
        shares = ", ".join(f"{k} {v:.1f}" for k, v in row["kernel_ms_by_kind"].items())
        print(f"({name}) {label}: {row['step_ms']:.1f} ms/step, {row['model_tflops']:.1f} TFLOP/s, "
              f"peak {row.get('peak_memory_gb', float('nan')):.2f} GB, compile {row['compile_s']:.0f} s; "
              f"kernel ms: {shares} (sum {row['kernel_ms_total']:.1f})", flush=True)
        for kernel in row.get("top_kernels_per_step", []):
            print(f"    {kernel['ms']:8.2f} ms/step {kernel['launches']:5d}x  {kernel['kernel'][:110]}")
    dtype = torch.bfloat16 if amp == "bf16" else torch.float32
    report["conv3d"] = conv3d_against_gemm(new_model().to(dtype), left.to(dtype), right.to(dtype), dtype,
                                           args.repeats)
    save()
    print(f"{'kind':<16}{'input':<28}{'fwd ms':>8}{'fwd TF/s':>9}{'f+b ms':>8}{'f+b TF/s':>9}{'f+b CL ms':>10}"
          f"{'GEMM TF/s':>10}")
    for r in report["conv3d"]:
        print(f"{r['kind']:<16}{str(r['input']):<28}{r['forward_ms']:>8.3f}{r['forward_tflops']:>9.1f}"
              f"{r['fwd_bwd_ms']:>8.3f}{r['fwd_bwd_tflops']:>9.1f}{r['fwd_bwd_channels_last_ms']:>10.3f}"
              f"{r['gemm_tflops']:>10.1f}")


if __name__ == "__main__":
    main()
