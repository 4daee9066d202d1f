"""Microbenchmarks of the msdc_ext ops against their PyTorch formulations.

For each op and shape: forward, backward and forward+backward over rotated input sets, in ms,
GB/s of the bytes the op must move (inputs read once, outputs written once), % of a
device-to-device copy timed the same way in the same run, and the peak memory allocated beyond
the inputs (CUDA only). Each is timed two ways (CUDA events on the GPU), as medians over many samples:
  - back to back (ms): a sample is BACK_TO_BACK calls in a row, so the CPU runs ahead as it does
    in training and the time is the GPU's. This is how flash-attention's benchmarks time
    (torch.utils.benchmark's timeit).
  - synchronized (synced ms): a sample is one call from an idle GPU, so it also holds the CPU
    time before the first kernel starts: Python, dispatch, autograd.

    python benchmarks/bench_ops.py --device cpu --json cpu.json
    python benchmarks/bench_ops.py --device cuda --dtype float32 --json $OUT/ops_cuda.json
"""
import argparse
import json
import math
import platform
import statistics
import time
from pathlib import Path

import torch

import msdc_ext
from msdc_ext import reference
from msdc_ext.arguments import POSITIVE_INT

# (op, label, shape). cost_volume: (B, C, D, H, W); gwc_volume: (B, C, G, D, H, W); soft_argmin:
# (B, D, H, W); upsample_soft_argmin: the low-res cost (B, D', H', W'), upsampled 4x; corr_pyramid_lookup:
# (B, H, W1, W2, levels, radius); corr_lookup_on_the_fly: (B, C, H, W1, W2, levels, radius). The lookups at
# RAFT-Stereo's training shape (1/4 of 320x720, 256 feature channels) and a Middlebury inference (1/4 of 2880x1984);
# CorrBlock1D is RAFT-Stereo's grid_sample formulation (reference.corr_pyramid_lookup), and the on-the-fly lookup
# runs against the stored pyramid built and looked up by msdc_ext and by CorrBlock1D. volume_pyramid_lookup:
# (B, C_features, H, W, C, D, levels, radius), IGEV's combined geometry lookup at its training shape (1/4 of
# 320x736, C = 8, D = 48): both pyramids built once, then IGEV_LOOKUPS lookups (22: IGEV's train_iters), against
# IGEV's geometry.py as written (reference.CombinedGeoEncodingVolume, whose sampler syncs with the host on every
# call) and the same grid_sample formulation without the sync (reference.volume_pyramid_lookup). Its disparities are
# uniform over the volume, pixel by pixel (no two neighbours' windows alike: the gathers' worst case), or, with a
# ninth entry "smooth", a random field that changes by about a bin every 4 px, as a network's estimates do away
# from edges (neighbours' windows overlap).
# The same 22 iterations for RAFT-Stereo: a corr_pyramid_lookup shape of seven numbers (B, C, H, W1, W2, levels,
# radius) builds the pyramid from features [B, C, H, W] and looks it up IGEV_LOOKUPS times.
IGEV_LOOKUPS = 22
SHAPES = {
    "cuda": [  # each op's main shape first, so a run cut short still has all four
        ("cost_volume", "train B8 C32 D48 64x128", (8, 32, 48, 64, 128)),
        ("soft_argmin", "full-res B8 D192 256x512", (8, 192, 256, 512)),
        ("gwc_volume", "gwcnet B8 C320 G40 D48 64x128", (8, 320, 40, 48, 64, 128)),
        ("upsample_soft_argmin", "B8 48x64x128 -> D192 256x512", (8, 48, 64, 128)),
        ("cost_volume", "kitti B1 C32 D48 96x312", (1, 32, 48, 96, 312)),
        ("soft_argmin", "kitti B1 D192 384x1248", (1, 192, 384, 1248)),
        ("upsample_soft_argmin", "kitti B1 48x96x312 -> 384x1248", (1, 48, 96, 312)),
        ("corr_pyramid_lookup", "raft train B8 80x180 L4 r4", (8, 80, 180, 180, 4, 4)),
        ("corr_lookup_on_the_fly", "raft train B8 C256 80x180 L4 r4", (8, 256, 80, 180, 180, 4, 4)),
        ("corr_pyramid_lookup", "middlebury B1 496x720 L4 r4", (1, 496, 720, 720, 4, 4)),
        ("corr_lookup_on_the_fly", "middlebury B1 C256 496x720 L4 r4", (1, 256, 496, 720, 720, 4, 4)),
        ("volume_pyramid_lookup", "igev train B8 C96 80x184 G8 D48 L2 r4 x22", (8, 96, 80, 184, 8, 48, 2, 4)),
        ("corr_pyramid_lookup", "raft B4 C256 80x180 L4 r4, pyramid + x22", (4, 256, 80, 180, 180, 4, 4)),
        ("volume_pyramid_lookup", "igev train B8 C96 80x184 G8 D48 L2 r4 x22, smooth disparities",
         (8, 96, 80, 184, 8, 48, 2, 4, "smooth")),
    ],
    "cpu": [
        ("cost_volume", "train/4 B2 C32 D48 64x128", (2, 32, 48, 64, 128)),
        ("soft_argmin", "B2 D192 128x256", (2, 192, 128, 256)),
        ("gwc_volume", "B1 C320 G40 D48 32x64", (1, 320, 40, 48, 32, 64)),
        ("upsample_soft_argmin", "B1 48x16x32 -> D192 64x128", (1, 48, 16, 32)),
        ("corr_pyramid_lookup", "B1 40x90 L4 r4", (1, 40, 90, 90, 4, 4)),
        ("corr_lookup_on_the_fly", "B1 C64 40x90 L4 r4", (1, 64, 40, 90, 90, 4, 4)),
        ("volume_pyramid_lookup", "igev B1 C32 40x92 G8 D48 L2 r4 x22", (1, 32, 40, 92, 8, 48, 2, 4)),
    ],
}


def synchronize(device):
    if device.type == "cuda":
        torch.cuda.synchronize(device)


BACK_TO_BACK = 10  # calls per back-to-back sample


def median_ms(run, input_sets, device, warmup, repeats, calls=1):
    """Median ms per call of run(inputs) over `repeats` samples of `calls` calls in a row, cycling
    through the input sets; the device is idle when each sample starts."""
    for i in range(warmup):
        run(input_sets[i % len(input_sets)])
    synchronize(device)
    times = []
    for i in range(repeats):
        batch = [input_sets[(i * calls + j) % len(input_sets)] for j in range(calls)]
        if device.type == "cuda":
            start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
            start.record()
            for inputs in batch:
                run(inputs)
            end.record()
            end.synchronize()
            times.append(start.elapsed_time(end) / calls)
        else:
            t0 = time.perf_counter()
            for inputs in batch:
                run(inputs)
            times.append((time.perf_counter() - t0) * 1e3 / calls)
    return statistics.median(times)


def timings_ms(run, input_sets, device, warmup, repeats):
    """{"ms": back to back, "synced ms": synchronized} for run. On the CPU, where nothing runs
    ahead, the two are one figure."""
    back_to_back = median_ms(run, input_sets, device, warmup, repeats, BACK_TO_BACK if device.type == "cuda" else 1)
    synced = median_ms(run, input_sets, device, 0, repeats) if device.type == "cuda" else back_to_back
    return {"ms": back_to_back, "synced ms": synced}


def copy_bandwidth(nbytes, device, warmup, repeats):
    """GB/s of a device-to-device copy of nbytes (bytes read + bytes written), timed both ways
    ({"ms": ..., "synced ms": ...} keys, as timings_ms)."""
    sets = [(torch.empty(nbytes // 4, device=device).uniform_(), torch.empty(nbytes // 4, device=device))
            for _ in range(2)]
    times = timings_ms(lambda s: s[1].copy_(s[0]), sets, device, warmup, repeats)
    return {timing: 2 * nbytes / ms / 1e6 for timing, ms in times.items()}


def peak_extra_mb(run, inputs, device):
    if device.type != "cuda":
        return None
    synchronize(device)
    torch.cuda.reset_peak_memory_stats(device)
    baseline = torch.cuda.memory_allocated(device)
    run(inputs)
    synchronize(device)
    return (torch.cuda.max_memory_allocated(device) - baseline) / 2**20


class Case:
    """One op at one shape: its input sets, the implementations and the bytes each mode must move."""

    def __init__(self, op, shape, dtype, device, n_sets, compile_reference):
        self.op, self.shape, self.dtype, self.device = op, shape, dtype, device
        element = torch.finfo(dtype).bits // 8
        self.differentiable = None  # the inputs that get gradients: all of them
        if op == "corr_pyramid_lookup" and len(shape) == 7:  # features in: the pyramid, then IGEV_LOOKUPS lookups
            B, C, H, W1, W2, levels, radius = shape
            widths = [W2 // 2**l for l in range(levels)]
            samples, pixels = B * levels * (2 * radius + 1) * H * W1 * element, B * H * W1
            windows = pixels * levels * (2 * radius + 2) * element
            # the lookups' bytes as for one lookup below, IGEV_LOOKUPS times (the pyramid's product is not counted)
            self.bytes = {"fwd": IGEV_LOOKUPS * (windows + 4 * pixels + samples),
                          "bwd": IGEV_LOOKUPS * (samples + 4 * pixels + sum(pixels * w for w in widths) * element)}
            self.input_sets = [(*self._features_of(B, C, H, W1, W2), self._disparity(B, H, W1)) for _ in range(n_sets)]
            self.differentiable = 2

            def iterations(lookup):
                def run(left, right, disparity):
                    pyramid = msdc_ext.corr_pyramid_1d(left, right, levels)
                    return tuple(lookup(pyramid, disparity + 0.5 * i, radius) for i in range(IGEV_LOOKUPS))
                return run

            self.impls = {"msdc_ext": iterations(msdc_ext.corr_pyramid_lookup),
                          "CorrBlock1D": iterations(reference.corr_pyramid_lookup)}
        elif op == "corr_pyramid_lookup":
            B, H, W1, W2, levels, radius = shape
            widths = [W2 // 2**l for l in range(levels)]
            samples, pixels = B * levels * (2 * radius + 1) * H * W1 * element, B * H * W1
            # forward: each pixel's window of 2r + 2 taps per level and its disparity in, the samples out;
            # backward: the samples' gradient and the disparity in, every level's gradient out
            windows = pixels * levels * (2 * radius + 2) * element
            self.bytes = {"fwd": windows + 4 * pixels + samples,
                          "bwd": samples + 4 * pixels + sum(pixels * w for w in widths) * element}
            self.input_sets = [(*(torch.randn(B, H, W1, w, device=device, dtype=dtype).requires_grad_()
                                  for w in widths), self._disparity(B, H, W1)) for _ in range(n_sets)]
            self.differentiable = levels  # as in RAFT-Stereo and IGEV, which detach the disparity
            self.impls = {"msdc_ext": lambda *a: msdc_ext.corr_pyramid_lookup(a[:-1], a[-1], radius),
                          "CorrBlock1D": lambda *a: reference.corr_pyramid_lookup(a[:-1], a[-1], radius)}
            if compile_reference:
                compiled = torch.compile(reference.corr_pyramid_lookup, dynamic=False)
                self.impls["compile(CorrBlock1D)"] = lambda *a: compiled(list(a[:-1]), a[-1], radius)
        elif op == "corr_lookup_on_the_fly":
            B, C, H, W1, W2, levels, radius = shape
            features = B * C * H * (W1 + sum(W2 // 2**l for l in range(levels))) * element
            samples, pixels = B * levels * (2 * radius + 1) * H * W1 * element, B * H * W1
            # the features and the disparity in, the samples out; backward: the samples' gradient in, the
            # features' gradients out (the correlation it builds is not counted)
            self.bytes = {"fwd": features + 4 * pixels + samples, "bwd": samples + 4 * pixels + features}
            self.input_sets = [(*self._features_of(B, C, H, W1, W2), self._disparity(B, H, W1)) for _ in range(n_sets)]
            self.differentiable = 2
            self.impls = {
                "msdc_ext": lambda l, r, d: msdc_ext.corr_lookup_on_the_fly(
                    l, msdc_ext.feature_pyramid_1d(r, levels), d, radius),
                "stored (msdc_ext)": lambda l, r, d: msdc_ext.corr_pyramid_lookup(
                    msdc_ext.corr_pyramid_1d(l, r, levels), d, radius),
                "CorrBlock1D": lambda l, r, d: reference.corr_pyramid_lookup(
                    msdc_ext.corr_pyramid_1d(l, r, levels), d, radius),
            }
        elif op == "volume_pyramid_lookup":
            B, F, H, W, C, D, levels, radius, *field = shape
            if field not in ([], ["smooth"]):
                raise ValueError(f"volume_pyramid_lookup: a shape's ninth entry can be 'smooth' only, got {field}")
            pixels, samples = B * H * W, 2 * radius + 1
            depths, widths = [D // 2**l for l in range(levels)], [W // 2**l for l in range(levels)]
            out = pixels * levels * (C + 1) * samples * element
            # forward, per lookup: each pixel's windows of 2r + 2 taps per channel and level and both disparities
            # in, the samples out; backward: the samples' gradient and the disparities in, every level's gradient
            # out (the lookups' gradients summed by autograd are not counted)
            windows = pixels * levels * (C + 1) * (2 * radius + 2) * element
            levels_bytes = (pixels * C * sum(depths) + pixels * sum(widths)) * element
            self.bytes = {"fwd": IGEV_LOOKUPS * (windows + 8 * pixels + out),
                          "bwd": IGEV_LOOKUPS * (out + 8 * pixels + levels_bytes)}
            self.input_sets = [(*self._features(B, F, H, W), torch.randn(B, C, D, H, W, device=device, dtype=dtype)
                                .requires_grad_(), self._volume_disparity(B, H, W, D, smooth=field == ["smooth"]))
                               for _ in range(n_sets)]
            self.differentiable = 3  # the features and the geometry volume; IGEV detaches the disparity
            coords = torch.arange(W, device=device, dtype=torch.float32).reshape(1, 1, W, 1).repeat(B, H, 1, 1)

            def lookups(block_class):
                def run(fmap1, fmap2, geo_volume, disp):
                    block = block_class(fmap1, fmap2, geo_volume, num_levels=levels, radius=radius)
                    return tuple(block(disp + 0.5 * i, coords) for i in range(IGEV_LOOKUPS))
                return run

            def grid_sample_block(fmap1, fmap2, geo_volume, num_levels, radius):
                geometry = msdc_ext.volume_pyramid_1d(geo_volume, num_levels)
                corr = msdc_ext.corr_pyramid_1d(fmap1, fmap2, num_levels, scaled=False)
                columns = torch.arange(W, device=device, dtype=torch.float32)
                return lambda disp, coords: reference.volume_pyramid_lookup(
                    geometry, disp, radius, corr, disp + (columns - coords.permute(0, 3, 1, 2)))

            self.impls = {"msdc_ext": lookups(msdc_ext.CombinedGeoEncodingLookup),
                          "grid_sample, no sync": lookups(grid_sample_block)}
            if dtype == torch.float32:  # IGEV builds its block from .float() tensors: its sampler takes no other
                self.impls["IGEV geometry.py"] = lookups(reference.CombinedGeoEncodingVolume)
        elif op == "cost_volume":
            B, C, D, H, W = shape
            feature, volume = B * C * H * W * element, B * 2 * C * D * H * W * element
            self.bytes = {"fwd": 2 * feature + volume, "bwd": volume + 2 * feature}
            self.input_sets = [self._features(B, C, H, W) for _ in range(n_sets)]
            self.impls = {
                "msdc_ext": lambda l, r: msdc_ext.cost_volume(l, r, D),
                "loop (PSMNet)": lambda l, r: reference.cost_volume_loop(l, r, D),
                "vectorized": lambda l, r: reference.cost_volume(l, r, D),
            }
            if compile_reference:
                compiled = torch.compile(reference.cost_volume, dynamic=False)
                self.impls["compile(vectorized)"] = lambda l, r: compiled(l, r, D)
        elif op == "gwc_volume":
            B, C, G, D, H, W = shape
            feature, volume = B * C * H * W * element, B * G * D * H * W * element
            # backward: the volume gradient and both features in, both feature gradients out
            self.bytes = {"fwd": 2 * feature + volume, "bwd": volume + 4 * feature}
            self.input_sets = [self._features(B, C, H, W) for _ in range(n_sets)]
            self.impls = {
                "msdc_ext": lambda l, r: msdc_ext.gwc_volume(l, r, D, G),
                "loop (GwcNet)": lambda l, r: reference.gwc_volume_loop(l, r, D, G),
            }
            if compile_reference:
                compiled = torch.compile(reference.gwc_volume_loop, dynamic=False)
                self.impls["compile(loop)"] = lambda l, r: compiled(l, r, D, G)
        else:
            B, D, H, W = shape
            scale = 4 if op == "upsample_soft_argmin" else 1
            cost, pixel = B * D * H * W * element, B * H * W * scale**2 * 4
            # forward: cost in, disparity + log-sum-exp out; backward: cost and 3 per-pixel
            # tensors in, the cost gradient out.
            self.bytes = {"fwd": cost + 2 * pixel, "bwd": 2 * cost + 3 * pixel}
            self.input_sets = [(torch.randn(shape, device=device, dtype=dtype).requires_grad_(),)
                               for _ in range(n_sets)]
            if op == "soft_argmin":
                self.impls = {"msdc_ext": msdc_ext.soft_argmin, "softmax+sum (PSMNet)": reference.soft_argmin}
                head = reference.soft_argmin
            else:
                self.impls = {"msdc_ext": msdc_ext.upsample_soft_argmin,
                              "interpolate+softmax": reference.upsample_soft_argmin}
                head = reference.upsample_soft_argmin
            if compile_reference:
                self.impls["compile(reference)"] = torch.compile(head, dynamic=False)
        self.bytes["fwd+bwd"] = self.bytes["fwd"] + self.bytes["bwd"]

    def _features(self, B, C, H, W):
        return tuple(torch.randn(B, C, H, W, device=self.device, dtype=self.dtype).requires_grad_()
                     for _ in range(2))

    def _features_of(self, B, C, H, W1, W2):
        return tuple(torch.randn(B, C, H, W, device=self.device, dtype=self.dtype).requires_grad_() for W in (W1, W2))

    def _volume_disparity(self, B, H, W, D, smooth):
        """Disparities over [0, D - 1): each pixel's own draw, or a field interpolated bilinearly between draws
        on a grid 64 px apart, which differ by a third of the range on average: at D = 48, about a bin every 4 px."""
        if not smooth:
            return torch.rand(B, 1, H, W, device=self.device) * (D - 1)
        rows, columns = math.ceil((H - 1) / 64) + 1, math.ceil((W - 1) / 64) + 1
        nodes = torch.rand(B, 1, rows, columns, device=self.device)
        field = torch.nn.functional.interpolate(nodes, size=(64 * (rows - 1) + 1, 64 * (columns - 1) + 1),
                                                mode="bilinear", align_corners=True)
        return field[..., :H, :W].contiguous() * (D - 1)

    def _disparity(self, B, H, W1):
        """Disparities of 0 to a third of the row, float32 as RAFT-Stereo keeps its coordinates."""
        return torch.rand(B, 1, H, W1, device=self.device) * (W1 / 3)

    def runners(self, impl):
        """(mode -> run(inputs)) for one implementation. The upstream gradient is made once per
        input set, outside the timing (it is not part of the op's bytes); bwd replays a graph
        built once per set."""
        fn = self.impls[impl]
        cache = {}

        def upstream(inputs, out):  # out: a tensor, or a tuple of them
            if id(inputs) not in cache:
                cache[id(inputs)] = tuple(torch.ones_like(t) for t in out) if isinstance(out, tuple) \
                    else torch.ones_like(out)
            return cache[id(inputs)]

        def forward(inputs):
            with torch.no_grad():
                fn(*inputs)

        def forward_backward(inputs):
            out = fn(*inputs)
            torch.autograd.grad(out, inputs[:self.differentiable], upstream(inputs, out))

        graphs = {}

        def backward(inputs):
            if id(inputs) not in graphs:
                graphs[id(inputs)] = fn(*inputs)
            out = graphs[id(inputs)]
            torch.autograd.grad(out, inputs[:self.differentiable], upstream(inputs, out), retain_graph=True)

        return {"fwd": forward, "bwd": backward, "fwd+bwd": forward_backward}, graphs


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--dtype", default="float32", choices=["float32", "float64", "float16", "bfloat16"])
    parser.add_argument("--ops", nargs="*",
                        default=["cost_volume", "soft_argmin", "gwc_volume", "upsample_soft_argmin",
                                 "corr_pyramid_lookup", "corr_lookup_on_the_fly", "volume_pyramid_lookup"])
    parser.add_argument("--repeats", type=POSITIVE_INT, default=None, help="timed runs per measurement")
    parser.add_argument("--no-compile", action="store_true", help="skip torch.compile(reference)")
    parser.add_argument("--ext-only", action="store_true", help="time msdc_ext alone (bench_ab.py's A/B runs)")
    parser.add_argument("--json", help="write the results here")
    args = parser.parse_args()

    device = torch.device(args.device)
    dtype = getattr(torch, args.dtype)
    cuda = device.type == "cuda"
    repeats = args.repeats or (30 if cuda else 5)
    warmup = 5 if cuda else 1
    n_sets = 3 if cuda else 1
    env = {
        "device": torch.cuda.get_device_name(device) if cuda else platform.processor() or platform.machine(),
        "torch": torch.__version__, "cuda": torch.version.cuda, "threads": torch.get_num_threads(),
        "dtype": args.dtype, "date": time.strftime("%Y-%m-%d"), "msdc_ext": str(Path(msdc_ext.__file__).parent),
    }
    print("# " + ", ".join(f"{k}={v}" for k, v in env.items()), flush=True)

    results = []
    for op, label, shape in SHAPES["cuda" if cuda else "cpu"]:
        if op not in args.ops:
            continue
        case = Case(op, shape, dtype, device, n_sets, compile_reference=not args.no_compile)
        copy_gbs = copy_bandwidth(case.bytes["fwd"], device, warmup, repeats)
        print(f"\n## {op} {label} {args.dtype}: copy {copy_gbs['ms']:.0f} GB/s back to back, "
              f"{copy_gbs['synced ms']:.0f} GB/s synchronized", flush=True)
        print(f"{'impl':<22}{'mode':<9}{'ms':>10}{'GB/s':>9}{'% copy':>8}{'synced ms':>11}{'% copy':>8}"
              f"{'peak MB':>10}{'speedup':>9}")
        ext_ms = {}
        for impl in ["msdc_ext"] if args.ext_only else case.impls:
            runs, graphs = case.runners(impl)
            for mode, run in runs.items():
                times = timings_ms(run, case.input_sets, device, warmup, repeats)
                peak = peak_extra_mb(run, case.input_sets[0], device) if mode != "bwd" else None
                ms, synced_ms = times["ms"], times["synced ms"]
                gbs, synced_gbs = case.bytes[mode] / ms / 1e6, case.bytes[mode] / synced_ms / 1e6
                if impl == "msdc_ext":
                    ext_ms[mode] = ms
                row = {"op": op, "shape": label, "dims": shape, "dtype": args.dtype, "impl": impl, "mode": mode,
                       "ms": ms, "GB/s": gbs, "pct_copy": 100 * gbs / copy_gbs["ms"], "copy_GB/s": copy_gbs["ms"],
                       "synced_ms": synced_ms,
                       "synced_pct_copy": 100 * synced_gbs / copy_gbs["synced ms"],
                       "synced_copy_GB/s": copy_gbs["synced ms"], "peak_extra_MB": peak,
                       "ext_speedup": ms / ext_ms[mode]}
                results.append(row)
                peak_text = f"{peak:10.0f}" if peak is not None else f"{'-':>10}"
                print(f"{impl:<22}{mode:<9}{ms:10.3f}{gbs:9.0f}{row['pct_copy']:7.0f}%{synced_ms:11.3f}"
                      f"{row['synced_pct_copy']:7.0f}%{peak_text}{row['ext_speedup']:8.1f}x", flush=True)
            graphs.clear()  # frees the retained autograd graphs before the next implementation
        del case
        if cuda:
            torch.cuda.empty_cache()
        if args.json:  # after every case, so a run cut short keeps what it measured
            with open(args.json, "w") as f:
                json.dump({"env": env, "results": results}, f, indent=1)
    print("\nspeedup = that implementation's time / msdc_ext's time (above 1: msdc_ext is faster)")


if __name__ == "__main__":
    main()
