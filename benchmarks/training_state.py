"""Moves a training run between time-boxed device calls, whose returned files are capped at 16 MiB:
`export` splits a checkpoint into weights (fp16), the two Adam moments (bf16, one file each) and
the rest (step, RNG, scaler, config); `import` rebuilds a checkpoint that `--resume` accepts.
The moments lose precision in bf16; the run continues from them as from a warm start.

    python benchmarks/training_state.py export runs/device/checkpoint.pt $OUT/state
    python benchmarks/training_state.py import runs/device_state runs/device/checkpoint.pt
"""
import argparse
import os

import torch


def export(checkpoint, folder):
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    os.makedirs(folder, exist_ok=True)
    torch.save({"model": {k: v.half() if v.is_floating_point() else v for k, v in state["model"].items()},
                "config": state["config"], "step": state["step"]}, os.path.join(folder, "weights.pt"))
    optimizer = state["optimizer"]
    for moment in ("exp_avg", "exp_avg_sq"):
        torch.save({i: s[moment].bfloat16() for i, s in optimizer["state"].items()},
                   os.path.join(folder, f"{moment}.pt"))
    steps = {i: s["step"] for i, s in optimizer["state"].items()}
    torch.save({"step": state["step"], "rng": state["rng"], "scaler": state["scaler"], "config": state["config"],
                "param_groups": optimizer["param_groups"], "optimizer_steps": steps},
               os.path.join(folder, "rest.pt"))


def restore(folder, checkpoint):
    weights = torch.load(os.path.join(folder, "weights.pt"), weights_only=False)
    rest = torch.load(os.path.join(folder, "rest.pt"), weights_only=False)
    moments = {m: torch.load(os.path.join(folder, f"{m}.pt"), weights_only=False) for m in ("exp_avg", "exp_avg_sq")}
    optimizer_state = {i: {"step": step, "exp_avg": moments["exp_avg"][i].float(),
                           "exp_avg_sq": moments["exp_avg_sq"][i].float()}
                       for i, step in rest["optimizer_steps"].items()}
    model = {k: v.float() if v.is_floating_point() else v for k, v in weights["model"].items()}
    os.makedirs(os.path.dirname(checkpoint) or ".", exist_ok=True)
    torch.save({"model": model, "optimizer": {"state": optimizer_state, "param_groups": rest["param_groups"]},
                "scaler": rest["scaler"], "step": rest["step"], "rng": rest["rng"], "config": rest["config"]},
               checkpoint)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("action", choices=["export", "import"])
    parser.add_argument("source")
    parser.add_argument("destination")
    args = parser.parse_args()
    (export if args.action == "export" else restore)(args.source, args.destination)


if __name__ == "__main__":
    main()
