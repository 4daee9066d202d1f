"""A/B of the msdc_ext ops: this tree's bench_ops.py on a base tree's msdc_ext and on this tree's,
alternated on one device, so that both sides see the same card, clocks, neighbours and timing
code. GPU figures compare only within one run; this puts the baseline in the same run.

The base tree is a built copy of another commit, for example main:
    mkdir ab_base && git archive main | tar -x -C ab_base
    (cd ab_base && python setup.py build_ext --inplace)   # device_run.sh's build step does this
    python benchmarks/bench_ab.py --base ab_base --rounds 2 --device cuda --ops gwc_volume --json ab.json
Arguments after the known ones go to bench_ops.py (--device, --dtype, --ops, --repeats). Only
msdc_ext is timed, back to back (bench_ops' "ms"). The table gives each round's median ms and the
ratio of the two medians.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

THIS_TREE = Path(__file__).resolve().parents[1]


def bench(tree, bench_args, json_path):
    """Runs this tree's bench_ops.py with tree's msdc_ext first on the path; returns its msdc_ext rows."""
    if not (tree / "msdc_ext" / "__init__.py").is_file():
        raise SystemExit(f"--base: {tree} has no msdc_ext package; expected a copy of the repository")
    script = THIS_TREE / "benchmarks" / "bench_ops.py"
    command = [sys.executable, str(script), "--ext-only", "--no-compile", "--json", str(json_path), *bench_args]
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tree), os.environ.get("PYTHONPATH", "")]))
    subprocess.run(command, cwd=tree, env=env, check=True, stdout=subprocess.DEVNULL)
    with open(json_path) as f:
        report = json.load(f)
    imported = Path(report["env"]["msdc_ext"]).resolve().parent
    if imported != tree:
        raise SystemExit(f"bench_ops.py imported msdc_ext from {imported}, not from {tree}")
    return report["env"], [row for row in report["results"] if row["impl"] == "msdc_ext"]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--base", type=Path, required=True, help="a built copy of the commit to compare against")
    parser.add_argument("--rounds", type=int, default=2, help="base, this tree, alternated this many times")
    parser.add_argument("--json", help="write the table and every round's rows here")
    args, bench_args = parser.parse_known_args()
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1, got {args.rounds}")
    base = args.base.resolve()
    if base == THIS_TREE:
        parser.error("--base must be another tree than this one")

    times = {}  # (op, shape, mode) -> {"base": [ms, ...], "this": [ms, ...]}
    rounds = []
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(args.rounds):
            for side, tree in (("base", base), ("this", THIS_TREE)):
                env, rows = bench(tree, bench_args, Path(scratch) / f"{side}{r}.json")
                rounds.append({"side": side, "round": r, "env": env, "results": rows})
                for row in rows:
                    times.setdefault((row["op"], row["shape"], row["mode"]), {"base": [], "this": []})[side].append(
                        row["ms"])
                print(f"round {r + 1} {side} done", flush=True)

    print(f"\n# {rounds[0]['env']['device']}, {rounds[0]['env']['dtype']}; base = {base}")
    print(f"{'op':<22}{'shape':<32}{'mode':<9}{'base ms':>16}{'this ms':>16}{'this/base':>10}")
    table = []
    for (op, shape, mode), by_side in times.items():
        ratio = statistics.median(by_side["this"]) / statistics.median(by_side["base"])
        table.append({"op": op, "shape": shape, "mode": mode, **by_side, "this_over_base": ratio})
        base_ms = "/".join(f"{ms:.3f}" for ms in by_side["base"])
        this_ms = "/".join(f"{ms:.3f}" for ms in by_side["this"])
        print(f"{op:<22}{shape:<32}{mode:<9}{base_ms:>16}{this_ms:>16}{ratio:10.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"base": str(base), "table": table, "rounds": rounds}, f, indent=1)


if __name__ == "__main__":
    main()
