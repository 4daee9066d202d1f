"""MSDC-Net's speed: `python -m msdc_ext bench` and benchmarks/bench_train.py.

- `train_step_throughput`: one training step (forward, the smooth-L1 loss, backward and an Adam
  update on random images), timed after warm-up; peak memory is what the step allocates on the GPU.
- `op_share`: the cost volume and the disparity head alone (forward + backward at the model's
  shapes), to give their share of a step.
- `inference_latency`: one B=1 prediction at a given size, eager in fp32, bf16 or fp16, compiled,
  replayed from a captured CUDA graph, or compiled and replayed as CUDA graphs (reduce-overhead).
"""
import collections
import statistics
import time

import torch

from . import ops, reference
from .arguments import MULTIPLE_OF_32, POSITIVE_INT
from .models import MSDCNet, msdcnet_small, pad_to_multiple
from .runtime import Autocast, autocast
from .train import train_step

__all__ = ["STEP_CONFIGS", "training_step", "train_step_throughput", "op_share", "inference_pair", "inference_latency",
           "INFERENCE_PATHS", "timed_runs", "median_call_ms", "step_arguments", "synchronize", "top_kernels"]


def synchronize(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed_runs(run, device, repeats, warmup):
    """Seconds of each of `repeats` synchronized calls of run(), after `warmup` calls; the peak
    memory statistics are reset after the warm-up."""
    for _ in range(warmup):
        run()
    synchronize(device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        synchronize(device)
        times.append(time.perf_counter() - start)
    return times


def median_call_ms(fn, device, repeats):
    """Median ms of fn() over `repeats` calls after 3 warm-up calls: CUDA events around each call
    on a GPU (the GPU's time, calls back to back), the wall clock on a CPU."""
    if device.type != "cuda":
        return 1e3 * statistics.median(timed_runs(fn, device, repeats, 3))
    for _ in range(3):
        fn()
    events = [(torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)) for _ in range(repeats)]
    for begin, end in events:
        begin.record()
        fn()
        end.record()
    torch.cuda.synchronize(device)
    return statistics.median(begin.elapsed_time(end) for begin, end in events)


def top_kernels(prof, count):
    """The `count` GPU kernels that take the most time in a torch.profiler profile: name, ms, launches."""
    totals, launches = collections.Counter(), collections.Counter()
    for event in prof.events():
        for kernel in getattr(event, "kernels", None) or []:
            totals[kernel.name] += kernel.duration / 1e3
            launches[kernel.name] += 1
    return [{"kernel": name[:160], "ms": ms, "launches": launches[name]} for name, ms in totals.most_common(count)]


def step_arguments(parser, steps=10):
    """The options every training-step benchmark takes: device, batch, size, timed steps."""
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch", type=POSITIVE_INT, default=8)
    parser.add_argument("--height", type=MULTIPLE_OF_32, default=256)
    parser.add_argument("--width", type=MULTIPLE_OF_32, default=512)
    parser.add_argument("--steps", type=POSITIVE_INT, default=steps, help="timed steps")


# The training-step configurations that bench_train.py times and profile_step.py profiles:
# (name, what it is, train_step_throughput's options); e-j each change one thing against (d)
FASTEST = dict(ops_impl="ext", amp="bf16", compile=True)
STEP_CONFIGS = [("a", "reference ops, fp32", dict(ops_impl="reference", amp="none")),
                ("b", "ext ops, fp32", dict(ops_impl="ext", amp="none")),
                ("c", "ext ops, bf16", dict(ops_impl="ext", amp="bf16")),
                ("d", "ext ops, bf16, torch.compile", FASTEST),
                ("e", "(d) + fused stem", dict(FASTEST, fused_stem=True)),
                ("f", "(d) + channels_last_3d", dict(FASTEST, channels_last=True)),
                ("g", "(d) + fused Adam", dict(FASTEST, fused_adam=True)),
                ("h", "(d), max-autotune without CUDA graphs",
                 dict(FASTEST, compile_mode="max-autotune-no-cudagraphs")),
                ("i", "(d), reduce-overhead (CUDA graphs)", dict(FASTEST, compile_mode="reduce-overhead")),
                ("j", "(d) at twice the batch", dict(FASTEST, batch_scale=2)),
                ("k", "(d) + (e) + (f) + (g)", dict(FASTEST, fused_stem=True, channels_last=True, fused_adam=True)),
                ("l", "(k), reduce-overhead (CUDA graphs)", dict(FASTEST, fused_stem=True, channels_last=True,
                                                               fused_adam=True, compile_mode="reduce-overhead")),
                ("m", "(k) + the 2D module in channels_last", dict(FASTEST, fused_stem=True, channels_last=True,
                                                                   fused_adam=True, channels_last_features=True))]


def training_step(device, batch=8, height=256, width=512, max_disp=192, ops_impl="ext", amp="none", compile=False,
                  small=False, fused_stem=False, channels_last=False, fused_adam=False, compile_mode=None,
                  channels_last_features=False):
    """(step, settings): a closure that runs one training step of a fresh network (seeded with 0) on fixed random
    images, the step `train` runs (`msdc_ext.train.train_step`), and the settings it runs with. `amp` is a
    resolved mode. The candidates for a faster step:
    `fused_stem` (the stem's first conv without the volume), `channels_last` (the 3D module's weights in
    channels_last_3d), `channels_last_features` (the 2D module's in channels_last), `fused_adam` (Adam's fused
    kernel) and `compile_mode` (torch.compile's mode, e.g. "reduce-overhead" for CUDA graphs)."""
    device = torch.device(device)
    torch.backends.cudnn.benchmark = True
    torch.manual_seed(0)
    model = (msdcnet_small if small else MSDCNet)(max_disp=max_disp, ops=ops_impl, fused_stem=fused_stem)
    model = model.to(device).train()
    if channels_last:
        model.matching.to(memory_format=torch.channels_last_3d)
    if channels_last_features:
        model.features.to(memory_format=torch.channels_last)
    optimizer = torch.optim.Adam(model.parameters(), lr=1e-3, fused=fused_adam or None)
    forward = torch.compile(Autocast(model, device, amp), mode=compile_mode) if compile else model
    generator = torch.Generator(device="cpu").manual_seed(0)
    left = torch.rand(batch, 3, height, width, generator=generator).to(device)
    right = torch.rand(batch, 3, height, width, generator=generator).to(device)
    gt = (torch.rand(batch, height, width, generator=generator) * (max_disp - 1)).to(device)
    scaler = torch.amp.GradScaler(device.type) if amp == "fp16" else None

    def step():
        train_step(forward, model.parameters(), optimizer, scaler, left, right, gt, None, max_disp, amp)

    settings = {"ops": ops_impl, "amp": amp, "compile": compile, "compile_mode": compile_mode, "fused_stem": fused_stem,
                "channels_last": channels_last, "channels_last_features": channels_last_features,
                "fused_adam": fused_adam}
    return step, settings


def train_step_throughput(device, batch=8, height=256, width=512, max_disp=192, steps=10, warmup=3, progress=None,
                          **options):
    """Median samples/s and peak memory (GB, CUDA only) of one `training_step` (its options), timed after
    warm-up, and the first warm-up step's seconds (torch.compile's work included); `progress` is called after each
    step."""
    device = torch.device(device)
    step, settings = training_step(device, batch, height, width, max_disp, **options)

    def run():
        step()
        if progress is not None:
            progress()

    first_step_s = None
    if warmup:
        start = time.perf_counter()
        run()
        synchronize(device)
        first_step_s = time.perf_counter() - start
    times = timed_runs(run, device, steps, max(warmup - 1, 0))
    result = dict(settings, batch=batch, size=[height, width], step_ms=1e3 * statistics.median(times),
                  samples_per_s=batch / statistics.median(times), first_step_s=first_step_s)
    if device.type == "cuda":
        result["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    return result


def op_share(device, batch=8, height=256, width=512, max_disp=192, ops_impl="ext", dtype=torch.float32,
             features=32):
    """Forward + backward ms (median of 10) of the cost volume and of the disparity head at the model's shapes."""
    device = torch.device(device)
    D, H, W = max_disp // 4, height // 4, width // 4
    left = torch.randn(batch, features, H, W, device=device, dtype=dtype, requires_grad=True)
    right = torch.randn_like(left, requires_grad=True)
    cost = torch.randn(batch, D, H, W, device=device, dtype=dtype, requires_grad=True)
    volume_op = ops.cost_volume if ops_impl == "ext" else reference.cost_volume
    head_op = ops.upsample_soft_argmin if ops_impl == "ext" else reference.upsample_soft_argmin

    def volume():
        out = volume_op(left, right, D)
        torch.autograd.grad(out, (left, right), torch.ones_like(out))

    def head():
        out = head_op(cost, 4)
        torch.autograd.grad(out, cost, torch.ones_like(out))

    return {"cost_volume_ms": median_call_ms(volume, device, 10), "head_ms": median_call_ms(head, device, 10)}


# path: (amp, how the forward runs)
INFERENCE_PATHS = {"eager fp32": ("none", "eager"), "eager bf16": ("bf16", "eager"),
                   "eager fp16": ("fp16", "eager"), "compiled fp16": ("fp16", "compiled"),
                   "CUDA graph fp16": ("fp16", "graph"), "compiled CUDA graph bf16": ("bf16", "reduce-overhead"),
                   "compiled CUDA graph fp16": ("fp16", "reduce-overhead")}


def inference_pair(height, width, small=False):
    """The B=1 pair inference_latency times, on the CPU, padded to the network's multiple as predict pads it: one
    held-out synthetic pair of height x width, or with `small` random images."""
    from .data.datasets import make_dataset
    from .data.synthetic import SyntheticConfig

    if small:
        left, right = torch.rand(2, 1, 3, height, width, generator=torch.Generator().manual_seed(0))
    else:
        pairs = make_dataset("synthetic", split="val", synthetic=SyntheticConfig(height=height, width=width), size=1)
        left, right = (view[None] for view in pairs[0][:2])
    return pad_to_multiple(left)[0], pad_to_multiple(right)[0]


def inference_latency(device, height, width, path, repeats=10, warmup=3, small=False, pair=None, reference=None):
    """Median ms and peak memory (GB, CUDA only) of one B=1 forward by one of INFERENCE_PATHS, the row's wall
    seconds (the compile or capture, warm-up and timing), and its disparity ([1, H', W'] float32, on the CPU).
    The network is the bundled paper-size one as load_checkpoint builds it (the fused stem), or with `small` the
    small test network with random weights; `pair` is inference_pair(height, width, small)'s, unless given. With
    `reference` (another path's disparity of the pair), the row also gives the largest and the mean |difference|
    from it in px."""
    from .inference import BUNDLED_WEIGHTS, load_checkpoint

    start = time.perf_counter()
    device = torch.device(device)
    amp, mode = INFERENCE_PATHS[path]
    if mode in ("graph", "reduce-overhead") and device.type != "cuda":
        raise ValueError("CUDA graphs need a CUDA device")
    torch.backends.cudnn.benchmark = True
    if small:
        model = msdcnet_small(fused_stem=True).to(device).eval()
    else:
        model = load_checkpoint(BUNDLED_WEIGHTS["paper"], device)[0]
    left, right = (view.to(device) for view in (pair or inference_pair(height, width, small)))
    # reduce-overhead: Inductor's kernels replayed as CUDA graphs, so that B=1's many small launches cost no host time
    if mode in ("compiled", "reduce-overhead"):
        torch._dynamo.reset()  # no Dynamo cache entry of another path (Inductor's on-disk caches stay)
        forward = torch.compile(Autocast(model, device, amp), mode=None if mode == "compiled" else mode)
    else:
        forward = model

    def run():
        with torch.no_grad(), autocast(device, amp):
            return forward(left, right)

    if mode == "graph":
        side = torch.cuda.Stream(device)
        side.wait_stream(torch.cuda.current_stream(device))
        with torch.cuda.stream(side):
            for _ in range(warmup):  # cuDNN's autotuning happens here, outside the capture
                run()
        torch.cuda.current_stream(device).wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            output = run()

        def replay():
            graph.replay()
            return output

        run = replay
    times = timed_runs(run, device, repeats, warmup)
    result = {"path": path, "size": [height, width], "ms": 1e3 * statistics.median(times)}
    if device.type == "cuda":
        result["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
    disparity = run().float().cpu()
    if reference is not None:
        difference = (disparity - reference).abs()
        result.update(max_difference_px=difference.max().item(), mean_difference_px=difference.mean().item())
    result["seconds"] = time.perf_counter() - start
    return result, disparity
