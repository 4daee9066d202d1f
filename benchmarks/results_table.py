"""Markdown table of a bench_ops.py JSON file, for benchmarks/RESULTS.md.

    python benchmarks/results_table.py ops_cuda_float32.json
"""
import json
import sys


def table(path):
    with open(path) as f:
        data = json.load(f)
    env = data["env"]
    lines = [f"{env['device']}, torch {env['torch']}, CUDA {env['cuda']}, {env['dtype']}, {env['date']}", "",
             "| op | shape | impl | mode | ms | GB/s | % copy | peak extra MB | speedup |",
             "|---|---|---|---|---:|---:|---:|---:|---:|"]
    for r in data["results"]:
        peak = "-" if r["peak_extra_MB"] is None else f"{r['peak_extra_MB']:.0f}"
        lines.append(f"| {r['op']} | {r['shape']} | {r['impl']} | {r['mode']} | {r['ms']:.3f} | {r['GB/s']:.0f} "
                     f"| {r['pct_copy']:.0f} % | {peak} | {r['ext_speedup']:.1f}x |")
    return "\n".join(lines)


if __name__ == "__main__":
    for path in sys.argv[1:]:
        print(table(path) + "\n")
