"""Write benchmarks/RESULTS.md from benchmarks/results/*.json.

    python benchmarks/results_table.py           # regenerate RESULTS.md
    python benchmarks/results_table.py --check   # exit 1 if RESULTS.md differs from what this would write

Each JSON file holds one run: {"card", "torch", "cuda", "date", "commit", "command", "note" (optional), "kind",
"results"}. "results" is a list of rows: bench_ops.py's for kind "ops", benchmarks/accuracy.py's for "accuracy", `eval
--shift-test`'s for "shift_test", benchmarks/shift_bias.py's for "shift_bias",
benchmarks/subpixel_readout.py's whole JSON (env and results) for "subpixel_readout", and
for "gwc_timing", "train_step", "step_profile" (profile_step.py's configs), "op_share", "ddp", "data_stream",
"concat_conv" (bench_concat_conv.py's), "training_legs" (gpu_suite.sh bench-legs') and "training_stability" the
small rows the renderers below read. For kinds "ablation" and "data_ablation" it is the table.json that
`python -m msdc_ext ablation` writes (the architecture study and the data study), rendered by that command's own
`msdc_ext.ablation.markdown_table` (so rendering needs the package installed). Output depends only on the files,
read in sorted order, and on that table format.
"""
import argparse
import json
import statistics
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS_DIR, OUTPUT = HERE / "results", HERE / "RESULTS.md"
PYTORCH_PATH = {"cost_volume": "loop (PSMNet)", "gwc_volume": "loop (GwcNet)", "soft_argmin": "softmax+sum (PSMNet)",
                "upsample_soft_argmin": "interpolate+softmax", "corr_pyramid_lookup": "CorrBlock1D",
                "corr_lookup_on_the_fly": "CorrBlock1D", "volume_pyramid_lookup": "IGEV geometry.py"}
NONE = "–"

HOW_TO = """\
```
python benchmarks/bench_ops.py --device cpu --json cpu_ops.json   # every op on the CPU, against its PyTorch paths
bash benchmarks/gpu_suite.sh build test bench sanitize            # on a GPU machine; bench_ops.py JSON under $OUT
bash benchmarks/gpu_suite.sh build timing                         # gwc_volume's time split (bench_gwc_timing.py)
python benchmarks/bench_train.py --json train.json                # the MSDC-Net training step, configs a-m
python benchmarks/profile_step.py --json profile.json             # where (d)'s and (k)'s step time goes
python benchmarks/shift_bias.py --json shift_bias.json            # the sub-pixel bias by texture, head and grid
python benchmarks/subpixel_readout.py --json readout.json         # does the cost hold the sub-pixel position?
python benchmarks/bench_synthetic.py --workers 0 2                # the synthetic training stream, pairs/s
python -m msdc_ext eval --shift-test                              # the weights' sub-pixel bias
python -m msdc_ext ablation --width compact --time-limit 3600 --crop 128 256 --batch-size 4 --workers 0  # Table 1
python benchmarks/results_table.py                                # then rewrite this page
```

To add figures, put the benchmark's rows (bench_ops.py's `results`, bench_train.py's `steps`, or the whole
`table.json` of `python -m msdc_ext ablation`) in
`benchmarks/results/<card>_<content>.json` with the fields above: card, torch, cuda, date, the short hash of the
commit measured, the exact command, an optional one-sentence note, and kind. Replace the file that held the same
figures instead of adding one beside it, then run the generator; `--check` (run by the tests) fails while this
page is out of date."""

LIMITS = [
    "soft_argmin at KITTI's B1 D192 384x1248 reaches 63.7 % (H100) and 64.8 % (H200) of copy forward + backward, "
    "against 77.8 % and 70.1 % at the B8 full-resolution shape.",
    "cost_volume's forward at KITTI's B1 shape reaches 86.0 % of copy on the H100, against 91.5 % at the B8 "
    "training shape.",
    "upsample_soft_argmin's % of copy (2.9 % and 3.9 % forward + backward on the H100) counts only the "
    "low-resolution cost and the per-pixel outputs, so it is not the head's figure of merit: that is the speed-up "
    "over interpolate + softmax (10.8-12.9x on the GPUs) and the peak memory (72 MB against 3076 MB at B8).",
    "cost_volume's CPU forward (54.05 ms, against 70.06 ms for the PSMNet loop) is bound by first-touch page "
    "faults of its fresh 101 MB output: `torch.empty(n).fill_(1)` of that size takes 52-55 ms on the same "
    "machine, against 14 ms into memory already mapped.",
    "soft_argmin's CPU backward (29.46 ms, against 50.54 ms for the PyTorch head) spends about 27 ms on the same "
    "first touch of its fresh 50 MB gradient.",
    "gwc_volume through autograd at GwcNet's size takes 0.502 ms back to back on the H200, against 0.436 ms for "
    "the same kernels as raw ops: that path is bound by the host's autograd and launch overhead, not by the GPU.",
    "corr_pyramid_lookup's backward writes every level's dense gradient, as any lookup's must: at RAFT-Stereo's "
    "training shape in float32 it takes 0.2207 ms on the H100, against 0.722 ms for CorrBlock1D's, and forward + "
    "backward 0.3468 ms (5.8x CorrBlock1D's), although the forward alone takes 0.04302 ms.",
    "corr_lookup_on_the_fly trades time for memory: in bfloat16 on the H100 its forward + backward takes 6.863 ms at "
    "the training shape, against 1.671 ms for the stored pyramid built and looked up by msdc_ext, and 19.26 ms "
    "against 8.344 ms at Middlebury's, where its peak is 753 MB against 1864 MB.",
    "concat_volume_conv3d at the bf16 stem shape, forward + backward: 2.054 ms against 5.372 ms for cost_volume + "
    "conv3d on the H200 (2.6x, 27.4 % of its peak memory; float32 7.6x), its taps batched matrix products and a "
    "forward of 0.4151 ms. In the same run the implementation before them, whose taps were cuDNN's convs, took "
    "2.101 ms (2.6x) with a forward of 0.5503 ms, and in float32 1.472 ms against the products' 1.88 ms: the "
    "products gain 2 % in bf16 and lose in float32, where they run without TF32 (matmul's default; cuDNN's convs "
    "take TF32), a difference not yet timed apart from the rest. The H200 profile of the op with cuDNN's tap convs "
    "put the two gathers, today's, at 0.548 and 0.267 ms of its 2.371 ms (those reading global memory took 0.95 "
    "and 0.51 ms), cuDNN's NCHW/NHWC transposes around the tap convs at 0.419 ms and the tap convs at 0.42 ms: all "
    "of the op's kernels took 1.72 ms, the rest the GPU waiting on the host's launches of two passes each way and "
    "the backward's autograd. Where the op's time goes with the products is not yet profiled.",
    "The training step by default, (k), takes 102.8 ms against (d)'s 128.7 ms on the H100 (77.8 against 62.2 "
    "samples/s) and 97.6 against 123.0 ms on the H200: not half. Its profile on the H100 (106.4 ms a step) puts 47.8 "
    "of its 95.3 ms of kernel time in the 3D convs and 24.5 ms in BatchNorm, ReLU and the adds. The stride-1 3D "
    "convs, which take most of that, already run forward in 0.53-0.86 of the time of a bf16 matrix product of their "
    "implicit-GEMM size (at 32-128 output channels bound by memory); the strided and transposed ones take 1.4-2.1 "
    "times theirs, but a fraction of a millisecond each. With no time between kernels and none of cuDNN's remaining "
    "layout transposes, the step would still take about two thirds of (d)'s: a step at half of (d)'s needs faster "
    "3D convs themselves (a weight gradient other than cuDNN's sm80 kernel, BatchNorm fused into the convs) more "
    "than another layout or launch path.",
    "B=1 inference at 384x1248 on the default path of predict, eval and demo on CUDA, compiled with CUDA graphs in "
    "fp16, takes 16.11 ms on the H200 against 47.7 ms eager in float32, and moves the disparities by 0.015 px on "
    "average (in bf16 17.42 ms and 0.138 px). On the H100 the bf16 path takes 16.8 ms against 52.15 ms eager in "
    "float32; its fp16 path is not yet measured there.",
    "volume_pyramid_lookup at IGEV's training shape (x22, float32), forward + backward: 22.6 ms on the H100, 3.0x "
    "IGEV's grid_sample formulation without its host syncs and 2.5x geometry.py as written (57.28 ms there, "
    "against 3.1x on the H200), at 2682 MB against 11372 and 3321 MB. Its forward reaches 19.3 % of copy with "
    "disparities uniform over the volume and 23.6 % with smooth ones, not 50 %: each pixel's 2r + 1 taps of each "
    "channel and level are gathers along D, whose stride in the volume is H x W, so neighbouring pixels share cache "
    "lines only where their disparities agree.",
    "The GPU renderer at e7cbf93 gave 628.8 pairs/s fused at batch 128 on the H100 (187.0 eager), with 0.86 ms of "
    "GPU time a pair: the training process's own work per batch takes the rest.",
    "Data-parallel scaling is measured only on the 2-core CPU with gloo (2 processes at 90.4 % efficiency); "
    "there is no multi-GPU figure.",
    "Table 1 at the compact width, after 60 minutes of one CPU core per variant, agrees with the paper at the top: "
    "MSDC-Net first (EPE 12.43 px), the single-scale 2D module with the multi-scale 3D one second (12.92 px). The "
    "two single-scale 3D variants run a third to a half as many steps in that time (500 and 542, against 1160 and "
    "1519) and had not yet learned (36.43 and 36.79 px), so their order says nothing, and no row is near the "
    "paper's figures after 50 epochs of Scene Flow.",
    "bf16 training on the CPU is neither finite nor reproducible (4 of 6 short runs finite, none bitwise equal): "
    "oneDNN's bf16 conv3d weight gradient differs in 299 of 300 identical calls and is not finite in all 300, so "
    "`--amp auto` is fp32 there (20 of 20 runs finite and bitwise equal).",
    "The training-data study is of 200-step fine-tunes, so it shows hints, not effects. The full recipe's two seeds "
    "give 6.44 and 6.76 px on its 32 held-out pairs and 2.32 and 2.17 px on Motorcycle. On the held-out pairs every "
    "row lies within 0.22 px of that span. On Motorcycle, leaving out any one change but the natural-image textures "
    "gives 2.39-2.66 px, above both seeds (all but the untextured-surface row by more than the seeds' 0.15 px); "
    "leaving out natural-image textures gives 2.12 px, just below them. So every change stays on by default.",
    "On an H200 host a training leg goes at the pace of its data: the 14 DataLoader workers alone render 64.6 "
    "pairs/s, below the 81.9 of (k)'s step alone. msdc_ext/weights/WEIGHTS.md records the legs: 67-71 pairs/s with "
    "the workers, and 34-42 with the pairs rendered on the GPU between the steps (after about 390 s on the first 100 "
    "steps, the renderer's compile included), so benchmarks/gpu_train.sh renders on the CPU unless DATA_DEVICE=cuda.",
    "End to end on the H200 (gpu_suite.sh bench-legs), a 90 s leg of (d)'s network (with train's fused Adam) and "
    "the 14 workers trains at 64.6 pairs/s once compiled, as fast as (d)'s step alone (65.0), so it does not tell "
    "which of the two sets its pace; the leg of (k) with the pairs rendered on the GPU logged no 20-step window "
    "within its 150 s, so the loop's own rate with GPU data is not measured.",
    "The bundled `msdcnet_paper.pt` (the paper-size network after 45,213 steps, 108 minutes on an H100 and an H200) "
    "is ahead of SGBM in EPE and bad-2 on Motorcycle (1.04 against 1.44 px, 7.2 % against 9.0 %) and on the held-out "
    "synthetic pairs in every band, but not yet at 1 px there: 3.88 px on all their pixels (SGBM 28.72 px) and 2.07 "
    "px on those visible in both views (SGBM 21.36 px). "
    "`msdcnet_compact.pt` (the compact preset, trained on two CPU cores) is behind it on both (15.65 and 2.02 px).",
]

NOT_MEASURED = [
    "cost_volume on the H200.",
    "gwc_volume's current kernels on the H100, and on either GPU against the GwcNet loop or torch.compile, "
    "with peak memory.",
    "torch.compile baselines for soft_argmin on either GPU and for upsample_soft_argmin on the H100.",
    "float16 on the GPU, and bfloat16 for the ops other than the lookups and concat_volume_conv3d.",
    "The training step's paths other than (d) with the current upsample_soft_argmin kernel, and (d) with it on the "
    "H100 (`python benchmarks/bench_train.py`), and data-parallel scaling on GPUs "
    "(`python benchmarks/bench_ddp.py --nprocs 1 2 4 8 --json ddp.json`).",
    "Table 1 at the paper width, or from a longer budget (on a GPU: `python -m msdc_ext ablation --width paper "
    "--time-limit 3600`).",
    "The training step's profile of (d) and (k) on the H200 in one run, (m)'s on either card "
    "(`PROFILE_SECONDS=400 PROFILE_ARGS=\"--configs dkm\" bash benchmarks/gpu_suite.sh build profile`), and (m)'s "
    "step beside (d) and (k) (`python benchmarks/bench_train.py --configs dkm`, whose compiles take about two "
    "minutes each).",
    "torch.compile of CorrBlock1D at the current commit, corr_lookup_on_the_fly in float32 on a GPU, and "
    "RAFT-Stereo's own CUDA corr_sampler, which is not built here.",
    "The GPU renderer's stream alone since 14554d0 (the augmentation's row shifts and colour mixes per batch), and "
    "a leg with each stream on one machine in one command (`DATA_DEVICE=cuda` and `DATA_DEVICE=cpu`).",
    "bench --inference's compiled + CUDA graph fp16 path, the default of predict, eval and demo on CUDA, on the H100 "
    "(`bash benchmarks/gpu_suite.sh proof`).",
    "concat_volume_conv3d's kernels with its taps as matrix products, on either card (`python "
    "benchmarks/bench_concat_conv.py --profile --dtypes bfloat16`), and the op with them on the H100.",
    "A TensorRT engine of the exported network (`python -m msdc_ext export --onnx msdcnet.onnx --fp16`, then "
    "TensorRT's ONNX parser) against `bench --inference`.",
]


def num(x):
    """A figure as stored when it has at most 5 significant digits, else to 4."""
    if x is None:
        return NONE
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int) or abs(x) >= 1e4:
        return f"{x:.0f}"
    text = repr(x)
    return text if len(text.replace(".", "").lstrip("-0")) <= 5 else f"{x:.4g}"


def pct(x):
    return NONE if x is None else f"{x} %" if isinstance(x, int) else f"{x:.1f} %"


def times(x):
    return NONE if x is None else f"{x:.1f}x"


def mb(x):
    return NONE if x is None else f"{x:.0f}"


def table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    return lines + ["| " + " | ".join(row) + " |" for row in rows]


def groups(rows, *keys):
    """Rows grouped by keys, in order of first appearance."""
    out = {}
    for r in rows:
        out.setdefault(tuple(r[k] for k in keys), []).append(r)
    return out


def main_rows(ref, src):
    """(op, cells) of the main table for each op and shape of one file."""
    rows = src["results"]
    if src["kind"] == "gwc_timing":
        raw = {r["mode"]: r for r in rows if r["path"] == "raw ops" and r["timer"] == "back to back"}
        first = rows[0]
        found = [(first["op"], first["shape"], first["dtype"], raw.get("fwd", {}), raw.get("fwd+bwd", {}), {}, {})]
    else:
        found = []
        for (op, shape, dtype), group in groups(rows, "op", "shape", "dtype").items():
            both = {r["impl"]: r for r in group if r["mode"] == "fwd+bwd"}
            fwd = next((r for r in group if r["impl"] == "msdc_ext" and r["mode"] == "fwd"), {})
            comp = next((r for impl, r in both.items() if impl.startswith("compile")), {})
            found.append((op, shape, dtype, fwd, both.get("msdc_ext", {}), both.get(PYTORCH_PATH[op], {}), comp))
    out = []
    for op, shape, dtype, fwd, both, base, comp in found:
        peaks = both.get("peak_extra_MB"), base.get("peak_extra_MB")
        peak = NONE if peaks == (None, None) else f"{mb(peaks[0])} / {mb(peaks[1])}"
        out.append((op, [op, shape, src["card"], dtype, num(fwd.get("ms")), pct(fwd.get("pct_copy")),
                         num(both.get("ms")), pct(both.get("pct_copy")), times(base.get("ext_speedup")),
                         times(comp.get("ext_speedup")), peak, src["date"], f"`{src['commit']}`", f"[{ref}]"]))
    return out


def ops_detail(src):
    rows = []
    for (op, shape, impl), group in groups(src["results"], "op", "shape", "impl").items():
        m = {r["mode"]: r for r in group}
        fwd, bwd, both = m.get("fwd", {}), m.get("bwd", {}), m.get("fwd+bwd", {})
        speedup = NONE if impl == "msdc_ext" else times(both.get("ext_speedup"))
        rows.append([op, shape, impl, num(fwd.get("ms")), num(bwd.get("ms")), num(both.get("ms")),
                     pct(fwd.get("pct_copy")), pct(both.get("pct_copy")), mb(both.get("peak_extra_MB")), speedup])
    return table(["op", "shape", "impl", "fwd ms", "bwd ms", "fwd+bwd ms", "fwd % copy", "fwd+bwd % copy",
                  "fwd+bwd peak extra MB", "fwd+bwd speed-up"], rows)


def gwc_detail(src):
    return table(["path", "timer", "mode", "ms", "% copy"],
                 [[r["path"], r["timer"], r["mode"], num(r["ms"]), pct(r["pct_copy"])] for r in src["results"]])


def train_detail(src):
    return table(["config", "ops", "amp", "torch.compile", "batch", "ms/step", "samples/s", "peak GB"],
                 [[f"({r['config']})", r["ops"], r["amp"], num(r["compile"]), num(r["batch"]), f"{r['step_ms']:.1f}",
                   f"{r['samples_per_s']:.1f}", f"{r['peak_memory_gb']:.2f}"] for r in src["results"]])


def op_share_detail(src):
    return table(["setting", "cost volume ms", "head ms"],
                 [[r["setting"], num(r["cost_volume_ms"]), num(r["head_ms"])] for r in src["results"]])


def ddp_detail(src):
    return table(["processes", "global batch", "samples/s", "samples/s a process", "efficiency"],
                 [[num(r["nprocs"]), num(r["global_batch"]), num(r["samples_per_s"]),
                   num(r["per_process_samples_per_s"]), pct(r["efficiency_pct"])] for r in src["results"]])


def stability_detail(src):
    return table(["check", "runs", "steps", "finite", "bitwise identical", "differing from the first"],
                 [[r["check"], num(r["runs"]), num(r["steps"]) if r["steps"] else "–", num(r["finite"]),
                   "yes" if r["bitwise_identical"] else "no", num(r["differing"]) if "differing" in r else "–"]
                  for r in src["results"]])


def data_stream_detail(src):
    def source(row):  # the CPU DataLoader's workers, or the GPU renderer with its drawing workers
        if "workers" in row:
            return f"CPU, {row['workers']} workers"
        return f"GPU, {'fused' if row['fused'] else 'eager'}, {row['draw_workers']} drawing workers"

    return table(["crop", "max_disp", "batch", "rendered", "pairs/s"],
                 [[r["size"], num(r["max_disp"]), num(r["batch"]), source(r), f"{r['pairs_per_s']:.1f}"]
                  for r in src["results"]])


def training_legs_detail(src):
    def rate(value):
        return NONE if value is None else f"{value:.1f}"

    return table(["config", "pairs from", "time limit s", "steps", "pairs/s once compiled", "first 20 steps' pairs/s"],
                 [[f"({r['config']})", r["data"], num(r["time_limit_s"]), num(r["steps"]),
                   rate(r["pairs_per_s"]), rate(r["first_window_pairs_per_s"])] for r in src["results"]])


def concat_conv_detail(src):
    return table(["shape", "dtype", "path", "fwd ms", "fwd+bwd ms", "fwd+bwd TFLOP/s", "peak extra MB",
                  "speed-up fwd+bwd", "peak memory ratio"],
                 [[r["shape"], r["dtype"], r["path"], num(r["fwd_ms"]), num(r["fwd_bwd_ms"]),
                   f"{r['fwd_bwd_tflops']:.1f}", f"{r['peak_extra_mb']:.0f}",
                   times(r["speedup_fwd_bwd"]) if "speedup_fwd_bwd" in r else NONE,
                   pct(100 * r["memory_ratio"]) if "memory_ratio" in r else NONE] for r in src["results"]])


def step_profile_detail(src):
    kinds = list(src["results"][0]["kernel_ms_by_kind"])
    out = table(["config", "ms/step", "model TFLOP/s", "peak GB", *(f"{k} ms" for k in kinds), "kernel ms"],
                [[f"({r['config']}) {r['label']}", num(r["step_ms"]), f"{r['model_tflops']:.1f}",
                  num(r["peak_memory_gb"]), *(f"{r['kernel_ms_by_kind'][k]:.1f}" for k in kinds),
                  f"{r['kernel_ms_total']:.1f}"] for r in src["results"]])
    for r in src["results"]:
        out += ["", f"({r['config']})'s kernels that take the most time a step:", ""]
        out += table(["kernel", "ms a step", "launches a step"],
                     [[f"`{k['kernel'][:90]}`", f"{k['ms']:.2f}", num(k["launches"])]
                      for k in r["top_kernels_per_step"]])
    if src.get("conv3d"):
        out += ["", "Each distinct 3D conv alone in bf16 (input [B, C, D, H, W]), against a bf16 matrix product of "
                "its implicit-GEMM size (M output positions, N output channels, K input channels x 27) timed in the "
                "same run:", ""]
        out += table(["layer", "input", "GEMM M x N x K", "fwd ms", "fwd TFLOP/s", "fwd+bwd ms",
                      "fwd+bwd ms, channels_last_3d", "GEMM ms", "GEMM TFLOP/s", "fwd / GEMM"],
                     [[r["kind"], "x".join(map(str, r["input"])), " x ".join(map(str, r["gemm_mnk"])),
                       num(r["forward_ms"]), f"{r['forward_tflops']:.1f}", num(r["fwd_bwd_ms"]),
                       num(r["fwd_bwd_channels_last_ms"]), num(r["gemm_ms"]), f"{r['gemm_tflops']:.1f}",
                       f"{r['forward_over_gemm']:.2f}"] for r in src["conv3d"]])
    return out


def inference_detail(src):
    return table(["size", "path", "ms", "peak GB", "mean / largest difference from eager fp32, px"],
                 [[f"{r['size'][0]}x{r['size'][1]}", r["path"], num(r["ms"]), num(r.get("peak_memory_gb")),
                   f"{r['mean_difference_px']:.3f} / {r['max_difference_px']:.2f}" if "mean_difference_px" in r
                   else NONE] for r in src["results"]])


def accuracy_detail(src):
    def band(metrics, key):
        return f"{metrics[key]['epe']:.2f}" if key in metrics else "–"

    return table(["data", "method", "EPE px", ">1 px", ">2 px", ">3 px", ">5 px", "D1", "EPE 0-48", "EPE 48-96",
                  "EPE 96-192"],
                 [[r["data"], r["method"], f"{r['metrics']['epe']:.2f}",
                   *(pct(r["metrics"][k]) for k in ("bad_1", "bad_2", "bad_3", "bad_5", "d1_all")),
                   band(r["metrics"], "band_0_48"), band(r["metrics"], "band_48_96"),
                   band(r["metrics"], "band_96_192")] for r in src["results"]])


def shift_test_detail(src):
    names = list(src["results"][0]["photographs"])
    out = table(["shift d px", "median signed error px", "mean signed error px", ">1 px",
                 *(f"median, {name}" for name in names)],
                [[f"{r['d']:g}", f"{r['median']:+.3f}", f"{r['mean']:+.3f}", f"{r['bad_1']:.2f} %",
                  *(f"{r['photographs'][name]['median']:+.3f}" for name in names)] for r in src["results"]])
    shifts = [r["d"] for r in src["results"]]
    if len(shifts) >= 8 and shifts == list(range(int(shifts[0]), int(shifts[0]) + len(shifts))):
        # whole shifts in a row: the error's part that repeats with the 4-px grid of the network's cost
        phases = {m: [r["median"] for r in src["results"] if r["d"] % 4 == m] for m in range(4)}
        out += ["", "The same medians by d mod 4 (the network's cost has one bin every 4 px), their mean over the "
                "shifts of each phase, and over all shifts:", ""]
        out += table(["d mod 4", "0", "1", "2", "3", "all"],
                     [["mean of the medians, px", *(f"{statistics.mean(phases[m]):+.3f}" for m in range(4)),
                       f"{statistics.mean(r['median'] for r in src['results']):+.3f}"]])
    return out


def shift_bias_detail(src):
    parts = {part: [r for r in src["results"] if r["part"] == part]
             for part in ("texture", "head", "sampling", "synthetic")}
    blocks = []  # one per part that the file holds, in this order
    if parts["texture"]:
        textures = parts["texture"]
        rows = []
        for r in textures:
            rows.append([f"{r['frequency']:g}", *(f"{m:+.3f}" for m in r["median"])])
            spans = zip(*r["median_per_image"])
            rows.append(["", *(f"{min(span):+.2f} to {max(span):+.2f}" for span in spans)])
        blocks.append([f"Median signed error (px) of the network on band-limited noise shifted by d px, pooled over "
                       f"{len(textures[0]['median_per_image'])} noise images, and below it the range of the images' "
                       "own medians:", "",
                       *table(["noise frequency, cycles/px", *(f"d {d:g}" for d in textures[0]["d"])], rows)])
    if parts["head"]:
        heads = parts["head"]
        shown = [i for i, d in enumerate(heads[0]["d"]) if d == int(d) or d in (1.5, 8.5)]
        blocks.append(["The head alone (upsample_soft_argmin) on a quadratic cost a (k - k0)^2 whose minimum lies at "
                       "d, error in px:", "",
                       *table(["sharpness a", *(f"d {heads[0]['d'][i]:g}" for i in shown), "smallest", "largest"],
                              [[f"{r['sharpness']:g}", *(f"{r['error'][i]:+.3f}" for i in shown),
                                f"{min(r['error']):+.3f}", f"{max(r['error']):+.3f}"] for r in heads])])
    for r in parts["sampling"]:
        median = {view: statistics.median(r[view]) for view in ("left", "right")}
        blocks.append([f"The generator's point samples against a 4x4 box filter over each pixel, RMS difference over "
                       f"the texture's contrast, median over the backgrounds of {r['scenes']} scenes: "
                       f"{median['left']:.4f} in the left view, {median['right']:.4f} in the right view."])
    for r in parts["synthetic"]:
        blocks.append([f"Signed error (px) of the network on {r['pairs']} of its held-out synthetic pairs (seed "
                       f"{r['seed']}'s), over the labelled pixels within {r['near']:g} px of the truth, by gt mod 4 "
                       "(half-pixel bins):", "", *phase_table(r)])
    return [line for i, block in enumerate(blocks) for line in ([""] if i else []) + block]


def phase_table(by_phase):
    """shift_bias.by_phase's figures as rows."""
    return table(["gt mod 4 px", *(f"{c:g}" for c in by_phase["centre"])],
                 [["median", *(f"{m:+.3f}" for m in by_phase["median"])],
                  ["mean", *(f"{m:+.3f}" for m in by_phase["mean"])],
                  ["pixels", *(f"{n:,}" for n in by_phase["pixels"])]])


def subpixel_readout_detail(src):
    shifts = {r["network"]: r for r in src["results"] if r["part"] == "shift_test"}
    held_out = {r["network"]: r for r in src["results"] if r["part"] == "held_out"}
    env = src["env"]
    d = next(iter(shifts.values()))["d"]
    rows = []
    for name, r in shifts.items():
        phases = [statistics.mean(m for x, m in zip(d, r["median"]) if x % 4 == phase) for phase in range(4)]
        scores = held_out.get(name)
        rows.append([name, *(f"{m:+.3f}" for m in r["median"]), *(f"{m:+.3f}" for m in phases),
                     f"{max(phases) - min(phases):.3f}",
                     *((f"{scores['epe']:.3f}", f"{scores['bad_1']:.2f} %", f"{scores['bad_3']:.2f} %") if scores
                       else (NONE,) * 3)])
    pairs = next(iter(held_out.values()))["pairs"] if held_out else 0
    evidence = {"phase": "p's place in its bin alone", "cost": "the cost around p",
                "cost+images": "the cost and the views compared around p"}
    return [f"A readout on {evidence[env['evidence']]}, fitted on {env['pixels']:,} pixels of {env['pairs']} "
            f"training pairs (seed {env['pair_seed']}) where p is within {env['near']:g} px of the truth: L1 there "
            f"{env['fit_l1_before']:.3f} px with p alone, {env['fit_l1_after']:.3f} px with the readout. Shift-test "
            f"medians (px) by d, their means by d mod 4 and the spread of those, then {pairs} held-out pairs (all "
            "pixels):", "",
            *table(["network", *(f"d {x:g}" for x in d), *(f"mod 4 = {m}" for m in range(4)), "spread", "EPE px",
                    ">1 px", ">3 px"], rows),
            *(line for name, scores in held_out.items() for line in
              ["", f"{name}: signed error on the held-out pairs' pixels where p is within {env['near']:g} px of the "
               "truth, by gt mod 4:", "", *phase_table(scores["by_phase"])])]


def ablation_detail(src):
    from msdc_ext.ablation import markdown_table  # the table `python -m msdc_ext ablation` prints

    return markdown_table(src["results"]).split("\n")


SECTIONS = [("accuracy", "Accuracy against classical stereo", accuracy_detail),
            ("shift_test", "Sub-pixel bias: photographs shifted by d px (eval --shift-test)", shift_test_detail),
            ("shift_bias", "Where the sub-pixel bias comes from (shift_bias.py)", shift_bias_detail),
            ("subpixel_readout", "Does the cost hold the sub-pixel position? (subpixel_readout.py)",
             subpixel_readout_detail),
            ("ablation", "The paper's Table 1: the four variants trained alike", ablation_detail),
            ("data_ablation", "Training data: each realism and augmentation change left out", ablation_detail),
            ("ops", "Every implementation", ops_detail), ("gwc_timing", "gwc_volume's time split", gwc_detail),
            ("train_step", "MSDC-Net training step", train_detail),
            ("step_profile", "Where a training step's GPU time goes (profile_step.py)", step_profile_detail),
            ("op_share", "op_share: the two fused ops alone at the model's shapes", op_share_detail),
            ("ddp", "Data-parallel smoke run", ddp_detail),
            ("data_stream", "The synthetic training stream", data_stream_detail),
            ("training_legs", "The training loop end to end (gpu_suite.sh bench-legs)", training_legs_detail),
            ("concat_conv", "concat_volume_conv3d against cost_volume + conv3d", concat_conv_detail),
            ("inference", "B=1 inference latency (bench --inference)", inference_detail),
            ("training_stability", "Short CPU trainings: finite and reproducible?", stability_detail)]


def render(sources):
    refs = {name: i for i, name in enumerate(sources, 1)}
    main = sorted((op, refs[name], i, cells) for name, src in sources.items() if src["kind"] in ("ops", "gwc_timing")
                  for i, (op, cells) in enumerate(main_rows(refs[name], src)))
    out = ["# Benchmark results", "",
           "Generated by `python benchmarks/results_table.py` from `benchmarks/results/*.json`; edit those, not this "
           "file. GPU figures compare only within one run on one card.", "",
           "## Current figures", ""]
    out += table(["op", "shape", "card", "dtype", "fwd ms", "fwd % copy", "fwd+bwd ms", "fwd+bwd % copy",
                  "vs PyTorch", "vs torch.compile", "peak extra MB, ours / PyTorch", "date", "commit", "source"],
                 [cells for *_, cells in main])
    out += ["", "Speed-ups are forward + backward: the other path's time over msdc_ext's. The PyTorch path is the "
            "PSMNet loop (cost_volume), the GwcNet loop (gwc_volume; correlation_volume is its G = 1 case), softmax "
            "+ sum (soft_argmin), interpolate + softmax (upsample_soft_argmin) and RAFT-Stereo's CorrBlock1D, "
            "grid_sample per level (the lookups). % copy is the op's bytes (inputs "
            "read once, outputs written once) over their time, against a copy of the forward's bytes timed the "
            "same way in the same run. Peak extra memory is above the inputs, forward + backward. Each source's "
            "note says how it was timed.", "", "## Sources", ""]
    for name, src in sources.items():
        cuda = f", CUDA {src['cuda']}" if src["cuda"] else ""
        note = f" {src['note']}" if src.get("note") else ""
        out.append(f"{refs[name]}. `{name}`: {src['card']}, torch {src['torch']}{cuda}, {src['date']}, commit "
                   f"`{src['commit']}`: `{src['command']}`.{note}")
    for kind, title, render_rows in SECTIONS:
        for name, src in sources.items():
            if src["kind"] == kind:
                out += ["", f"## {title}: {src['card']}, {src['date']}, `{src['commit']}` [{refs[name]}]", ""]
                out += render_rows(src)
    out += ["", "## How to reproduce", "", HOW_TO, "", "## Known limits", ""] + [f"- {x}" for x in LIMITS]
    out += ["", "## Not in these tables", ""] + [f"- {x}" for x in NOT_MEASURED]
    return "\n".join(out) + "\n"


def load(directory=RESULTS_DIR):
    return {path.name: json.loads(path.read_text()) for path in sorted(directory.glob("*.json"))}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--check", action="store_true", help="exit 1 if RESULTS.md is out of date")
    args = parser.parse_args()
    text = render(load())
    if args.check:
        if not OUTPUT.exists() or OUTPUT.read_text() != text:
            print(f"{OUTPUT.relative_to(HERE.parent)} is out of date: run python benchmarks/results_table.py")
            return 1
        return 0
    OUTPUT.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
