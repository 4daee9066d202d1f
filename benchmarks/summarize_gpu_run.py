"""The headline figures of a GPU suite run, beside their goals, as one Markdown table: read from the JSON files that
`bash benchmarks/gpu_suite.sh proof` writes under a folder (concat_conv.json, ops_cuda_float32.json, train_cuda.json,
inference.jsonl; ops_cuda_bfloat16.json too where BENCH_DTYPES adds bfloat16, leg_d.jsonl and leg_k.jsonl where the
bench-legs step ran). A file that is missing gives a row that says so.

    python benchmarks/summarize_gpu_run.py runs/gpu_suite
"""
import argparse
import json
from pathlib import Path


def load(folder, name):
    path = folder / name
    if not path.exists():
        return None
    if path.suffix == ".jsonl":
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip().startswith("{")]
    return json.loads(path.read_text())


def concat_rows(report):
    if report is None:
        return [("concat_volume_conv3d bf16, fwd+bwd vs cost_volume + conv3d", "not run", ">= 3x, <= 25 % memory")]
    rows = []
    for row in report["results"]:
        if row.get("path") == "concat_volume_conv3d" and "speedup_fwd_bwd" in row:
            rows.append((f"concat_volume_conv3d {row['dtype']} {row['shape']}, fwd+bwd vs cost_volume + conv3d",
                         f"{row['speedup_fwd_bwd']:.2f}x" + (f", {100 * row['memory_ratio']:.1f} % memory"
                                                              if "memory_ratio" in row else ""),
                         ">= 3x, <= 25 % memory (bf16)"))
    return rows


def lookup_rows(report, dtype):
    if report is None:
        return [(f"lookups {dtype}", "not run", "")]
    rows = []
    by_key = {(r["op"], r["shape"], r["impl"], r["mode"]): r for r in report["results"]}
    for (op, shape, impl, mode), row in by_key.items():
        if impl == "msdc_ext" or mode != "fwd+bwd":
            continue
        ours = by_key.get((op, shape, "msdc_ext", "fwd+bwd"))
        forward = by_key.get((op, shape, "msdc_ext", "fwd"))
        memory = ""
        if ours and ours.get("peak_extra_MB") and row.get("peak_extra_MB"):
            memory = f", {ours['peak_extra_MB']:.0f} / {row['peak_extra_MB']:.0f} MB"
        copy = f", fwd {forward['pct_copy']:.0f} % of copy" if forward else ""
        goal = ">= 3x, memory no higher, fwd >= 50 % of copy" if op == "volume_pyramid_lookup" else ">= 3x"
        rows.append((f"{op} {dtype} {shape}, fwd+bwd vs {impl}", f"{row['ext_speedup']:.2f}x{memory}{copy}", goal))
    return rows


def train_rows(report):
    if report is None:
        return [("training step, paper model B8 256x512 bf16", "not run", ">= 2x (d)")]
    steps = {row["config"]: row for row in report["steps"] if "samples_per_s" in row}
    if "d" not in steps:
        return [("training step (d)", "not measured", ">= 2x (d)")]
    base = steps["d"]
    rows = [("training step (d): ext, bf16, compile", f"{base['samples_per_s']:.1f} samples/s, "
             f"{base['peak_memory_gb']:.2f} GB", "")]
    for name, row in steps.items():
        if name != "d":
            rows.append((f"training step ({name})", f"{row['samples_per_s']:.1f} samples/s = "
                         f"{row['samples_per_s'] / base['samples_per_s']:.2f}x (d), {row['peak_memory_gb']:.2f} GB",
                         ">= 2x (d), peak <= (d)'s"))
    return rows


def inference_rows(rows):
    if not rows:
        return [("B=1 inference 384x1248", "not run", "<= 25 ms")]
    timed = [row for row in rows if "ms" in row]
    result = []
    for size in sorted({tuple(row["size"]) for row in timed}):
        at_size = [row for row in timed if tuple(row["size"]) == size]
        fastest = min(at_size, key=lambda row: row["ms"])
        others = ", ".join(f"{row['path']} {row['ms']:.1f}" for row in at_size if row is not fastest)
        # its disparity against the first path's (eager fp32)
        difference = (f", mean |difference| {fastest['mean_difference_px']:.3f} px"
                      if "mean_difference_px" in fastest else "")
        result.append((f"B=1 inference {size[0]}x{size[1]}",
                       f"{fastest['ms']:.1f} ms ({fastest['path']}{difference}; {others})",
                       "<= 25 ms" if size == (384, 1248) else ""))
    return result


def leg_rows(legs):
    """bench-legs' two legs: the loop's own pairs/s (the median of its logged windows but the first, which holds the
    compile), and the steps each reached in its time."""
    measured = {}
    for name, rows in legs.items():
        windows = [row["samples_per_s"] for row in rows or [] if "samples_per_s" in row][1:]
        if windows:
            measured[name] = (sorted(windows)[len(windows) // 2], max(row["step"] for row in rows))
    if len(measured) < 2:
        return [("end to end: a leg of (d) with CPU workers, one of (k) with GPU data", "not run", "(k) >= 2x (d)")]
    (d_rate, d_steps), (k_rate, k_steps) = measured["d"], measured["k"]
    return [("end to end: a leg of (d) with CPU workers, one of (k) with GPU data",
             f"{d_rate:.1f} and {k_rate:.1f} pairs/s = {k_rate / d_rate:.2f}x; {d_steps} and {k_steps} steps",
             "(k) >= 2x (d)")]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("folder", type=Path)
    folder = parser.parse_args().folder
    rows = [*train_rows(load(folder, "train_cuda.json")), *inference_rows(load(folder, "inference.jsonl")),
            *concat_rows(load(folder, "concat_conv.json")),
            *leg_rows({name: load(folder, f"leg_{name}.jsonl") for name in "dk"}),
            *lookup_rows(load(folder, "ops_cuda_float32.json"), "float32"),
            *lookup_rows(load(folder, "ops_cuda_bfloat16.json"), "bfloat16")]
    print("| what | measured | goal |\n|---|---|---|")
    for what, measured, goal in rows:
        print(f"| {what} | {measured} | {goal} |")


if __name__ == "__main__":
    main()
