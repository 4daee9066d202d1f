"""Is short CPU training finite and reproducible? Runs the small network's training (64x128 crops,
D32, batch 2, in the training process) several times with one precision and reports, per run,
whether the loss stayed finite, the step where it stopped, and whether the losses of all runs
agree bit for bit.

    python benchmarks/cpu_training_stability.py --runs 20 --steps 30                # the default: fp32
    python benchmarks/cpu_training_stability.py --runs 10 --steps 30 --amp bf16     # PyTorch's bf16 CPU path
    python benchmarks/cpu_training_stability.py --amp bf16 --locate                 # the first non-finite layer
    python benchmarks/cpu_training_stability.py --kernel --threads 1                # the kernel at fault

--locate runs steps with a hook on every module's forward output and every parameter's gradient,
and prints the first module (in execution order) whose output or gradient is not finite. In bf16
it finds the weight gradient of a 3D conv (16 -> 16 channels at 2x4x8) with finite inputs and
output gradient. --kernel repeats that conv's backward on fixed bf16 tensors through oneDNN and
through PyTorch's native kernel: with torch 2.13.0's oneDNN 3.12 the oneDNN weight gradient
differs between identical calls and is often not finite (with 2 threads; it has been seen with one
thread too, though not in every run), while the native kernel is bitwise stable. That is why
`--amp auto` means fp32 on the CPU.
"""
import argparse
import json
import math
import tempfile

import torch

from msdc_ext.arguments import POSITIVE_INT
from msdc_ext.config import TrainConfig
from msdc_ext.inference import build_model
from msdc_ext.train import train, train_step, training_datasets


def config(out_dir, steps, amp, seed=0):
    return TrainConfig(out_dir=out_dir, model="small", max_disp=32, crop=(64, 128), batch_size=2, steps=steps,
                       val_size=0, workers=0, device="cpu", amp=amp, log_every=1, progress=False,
                       tensorboard=False, checkpoint_every=10**6, seed=seed)


def one_run(steps, amp):
    with tempfile.TemporaryDirectory() as folder:
        try:
            train(config(folder, steps, amp))
            stopped = None
        except FloatingPointError as error:
            stopped = str(error)
        with open(f"{folder}/metrics.jsonl") as f:
            losses = [json.loads(line)["loss"] for line in f]
    return losses, stopped


def locate(steps, amp):
    """Trains step by step, checking every module output and parameter gradient for inf/NaN."""
    cfg = config("", steps, amp)
    torch.manual_seed(cfg.seed)
    model = build_model({"model": cfg.model, "max_disp": cfg.max_disp}).train()
    optimizer = torch.optim.Adam(model.parameters(), lr=cfg.lr)
    names = {module: name for name, module in model.named_modules()}
    found = []

    def check_output(module, inputs, output):
        outputs = output if isinstance(output, (tuple, list)) else (output,)
        for tensor in outputs:
            if isinstance(tensor, torch.Tensor) and tensor.is_floating_point() and not found \
                    and not torch.isfinite(tensor).all():
                tensors = [t for t in inputs if isinstance(t, torch.Tensor)]
                finite_in = all(torch.isfinite(t).all() for t in tensors)
                found.append(f"forward of {names[module] or 'model'} ({type(module).__name__}, {tensor.dtype}): "
                             f"{'finite inputs' if finite_in else 'non-finite inputs'}, "
                             f"max |input| {max(float(t.abs().max()) for t in tensors):.3g}")

    for module in model.modules():
        module.register_forward_hook(check_output)
    train_set, _ = training_datasets(cfg)
    for step in range(steps):
        batch = [torch.stack(items) for items in zip(*(train_set[step * cfg.batch_size + i] for i in range(2)))]
        loss = train_step(model, model.parameters(), optimizer, None, *batch, cfg.max_disp, amp, lr=cfg.lr)
        if not found and not math.isfinite(float(loss)):
            found.append(f"the loss ({float(loss)}) with finite activations: the backward or the update")
        for name, parameter in model.named_parameters():
            if not found and parameter.grad is not None and not torch.isfinite(parameter.grad).all():
                found.append(f"gradient of {name}")
            if not found and not torch.isfinite(parameter).all():
                found.append(f"parameter {name} after the update")
        if found:
            return f"step {step + 1}: {found[0]}"
    return f"all {steps} steps finite"


def repeat_conv3d_backward(calls=300, shape=(2, 16, 2, 4, 8)):
    """Counts, for oneDNN and the native kernel, the calls whose bf16 gradients are not finite or
    differ from the first call's, on the same inputs."""
    torch.manual_seed(0)
    x = torch.randn(shape).bfloat16()
    weight = (0.1 * torch.randn(shape[1], shape[1], 3, 3, 3)).bfloat16()
    grad = (0.01 * torch.randn(shape)).bfloat16()
    options = dict(bias_sizes=None, stride=[1] * 3, padding=[1] * 3, dilation=[1] * 3, transposed=False,
                   output_padding=[0] * 3, groups=1, output_mask=[True, True, False])
    for onednn in (True, False):
        with torch.backends.mkldnn.flags(enabled=onednn):
            first, nonfinite, differ = None, 0, 0
            for _ in range(calls):
                grad_input, grad_weight, _ = torch.ops.aten.convolution_backward(grad, x, weight, **options)
                nonfinite += int(not (torch.isfinite(grad_input).all() and torch.isfinite(grad_weight).all()))
                if first is None:
                    first = (grad_input.clone(), grad_weight.clone())
                else:
                    differ += int(not (torch.equal(first[0], grad_input) and torch.equal(first[1], grad_weight)))
        print(f"conv3d backward, bf16, {shape}, {torch.get_num_threads()} threads, {'oneDNN' if onednn else 'native'}: "
              f"{nonfinite} of {calls} calls not finite, {differ} differ from the first", flush=True)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--runs", type=POSITIVE_INT, default=20)
    parser.add_argument("--steps", type=POSITIVE_INT, default=30)
    parser.add_argument("--amp", default="auto", choices=["auto", "none", "bf16"])
    parser.add_argument("--locate", action="store_true", help="find the first non-finite layer instead")
    parser.add_argument("--kernel", action="store_true", help="repeat the faulty conv3d backward instead")
    parser.add_argument("--threads", type=POSITIVE_INT, help="torch's CPU threads (default: torch's own choice)")
    parser.add_argument("--json", help="write the per-run results here")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.kernel:
        repeat_conv3d_backward()
        return
    if args.locate:
        print(locate(args.steps, args.amp))
        return
    results = []
    for run in range(args.runs):
        losses, stopped = one_run(args.steps, args.amp)
        results.append({"run": run, "steps": len(losses), "stopped": stopped, "losses": losses})
        print(f"run {run}: {len(losses)} steps, last loss {losses[-1] if losses else float('nan'):.6f}"
              + (f", stopped: {stopped}" if stopped else ""), flush=True)
    finite = sum(r["stopped"] is None for r in results)
    identical = all(r["losses"] == results[0]["losses"] for r in results)
    print(f"amp {args.amp}: {finite} of {args.runs} runs finite for {args.steps} steps; losses bitwise identical "
          f"across runs: {identical}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"amp": args.amp, "steps": args.steps, "runs": results, "identical": identical}, f)


if __name__ == "__main__":
    main()
