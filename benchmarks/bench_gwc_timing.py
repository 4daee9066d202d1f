"""Where gwc_volume's forward+backward time goes, at GwcNet's shape (B8 C320 G40 D48 64x128, fp32).

bench_ops.py times the op as a user calls it, through autograd. This splits that figure: the same
fwd+bwd through autograd, through the raw ops (no autograd), and replayed from a CUDA graph (GPU
time alone), each timed with bench_ops' two timers: back to back (the CPU runs ahead, as in
training) and synchronized per call. % copy is against a
device-to-device copy timed the same way in the same run; the bytes are bench_ops' for this op.

    python benchmarks/bench_gwc_timing.py             # the table
    ncu -k regex:gwc --launch-skip 2 --launch-count 2 python benchmarks/bench_gwc_timing.py --profile
"""
import argparse

import torch
from bench_ops import Case, copy_bandwidth, timings_ms

import msdc_ext

SHAPE = (8, 320, 40, 48, 64, 128)  # B, C, G, D, H, W
WARMUP, REPEATS = 5, 30


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", action="store_true", help="two fwd+bwd calls and exit (for ncu)")
    args = parser.parse_args()
    device = torch.device("cuda")
    _, _, G, D, _, _ = SHAPE
    # 3 rotated input sets of 168 MB: none stays in L2
    case = Case("gwc_volume", SHAPE, torch.float32, device, 1 if args.profile else 3, compile_reference=False)
    upstream = {id(inputs): torch.ones(SHAPE[0], G, D, *SHAPE[4:], device=device) for inputs in case.input_sets}

    def autograd_fwd_bwd(inputs):
        torch.autograd.grad(msdc_ext.gwc_volume(*inputs, D, G), inputs, upstream[id(inputs)])

    if args.profile:
        for _ in range(2):
            autograd_fwd_bwd(case.input_sets[0])
        torch.cuda.synchronize()
        return

    def raw_fwd(inputs):
        torch.ops.msdc_ext.gwc_volume(*(t.detach() for t in inputs), D, G)

    def raw_bwd(inputs):
        torch.ops.msdc_ext._gwc_volume_backward(upstream[id(inputs)], *(t.detach() for t in inputs))

    def raw_fwd_bwd(inputs):
        raw_fwd(inputs)
        raw_bwd(inputs)

    graphs = {}
    for inputs in case.input_sets:
        side = torch.cuda.Stream()  # warm up off the capture stream, as torch.cuda.graphs asks
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            raw_fwd_bwd(inputs)
        torch.cuda.current_stream().wait_stream(side)
        graphs[id(inputs)] = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graphs[id(inputs)]):
            raw_fwd_bwd(inputs)

    copy_gbs = copy_bandwidth(case.bytes["fwd"], device, WARMUP, REPEATS)
    print(f"# {torch.cuda.get_device_name(device)}, torch {torch.__version__}, msdc_ext {msdc_ext.__file__}, "
          f"copy {copy_gbs['ms']:.0f} GB/s back to back, {copy_gbs['synced ms']:.0f} GB/s synchronized")
    print(f"{'path':<18}{'mode':<9}{'back-to-back ms':>16}{'% copy':>8}{'synced ms':>11}{'% copy':>8}")
    for name, run, mode in [("autograd", autograd_fwd_bwd, "fwd+bwd"), ("raw ops", raw_fwd_bwd, "fwd+bwd"),
                            ("CUDA graph", lambda inputs: graphs[id(inputs)].replay(), "fwd+bwd"),
                            ("raw ops", raw_fwd, "fwd"), ("raw ops", raw_bwd, "bwd")]:
        times = timings_ms(run, case.input_sets, device, WARMUP, REPEATS)
        cells = "".join(f"{times[timing]:{width}.3f}{case.bytes[mode] / times[timing] / 1e6 / copy_gbs[timing]:8.1%}"
                        for timing, width in (("ms", 16), ("synced ms", 11)))
        print(f"{name:<18}{mode:<9}{cells}", flush=True)


if __name__ == "__main__":
    main()
