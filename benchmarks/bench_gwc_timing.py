"""Where gwc_volume's forward+backward time goes, at GwcNet's shape (B8 C320 G40 D48 64x128, fp32).

bench_ops.py times the op as a user calls it: autograd, one synchronized call per sample. This
splits that figure: the same fwd+bwd through autograd, through the raw ops (no autograd), and
replayed from a CUDA graph (GPU time alone), each timed synchronized per call (bench_ops' timer)
and back to back (30 calls between two events, so the CPU runs ahead as in training). % copy is
against a device-to-device copy in the same run; the bytes are bench_ops' for this op.

    python benchmarks/bench_gwc_timing.py             # the table
    ncu -k regex:gwc --launch-skip 2 --launch-count 2 python benchmarks/bench_gwc_timing.py --profile
"""
import argparse

import torch

import msdc_ext
from bench_ops import Case, copy_bandwidth, median_ms

SHAPE = (8, 320, 40, 48, 64, 128)  # B, C, G, D, H, W
WARMUP, REPEATS, BACK_TO_BACK = 5, 50, 30


def back_to_back_ms(run, input_sets):
    for i in range(WARMUP):
        run(input_sets[i % len(input_sets)])
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for i in range(BACK_TO_BACK):
        run(input_sets[i % len(input_sets)])
    end.record()
    end.synchronize()
    return start.elapsed_time(end) / BACK_TO_BACK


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
          f"copy {copy_gbs:.0f} GB/s")
    print(f"{'path':<18}{'mode':<9}{'synced ms':>10}{'% copy':>8}{'back-to-back ms':>17}{'% copy':>8}")
    for name, run, mode in [("autograd", autograd_fwd_bwd, "fwd+bwd"), ("raw ops", raw_fwd_bwd, "fwd+bwd"),
                            ("CUDA graph", lambda inputs: graphs[id(inputs)].replay(), "fwd+bwd"),
                            ("raw ops", raw_fwd, "fwd"), ("raw ops", raw_bwd, "bwd")]:
        synced = median_ms(run, case.input_sets, device, WARMUP, REPEATS)
        overlapped = back_to_back_ms(run, case.input_sets)
        cells = [(ms, case.bytes[mode] / ms / 1e6 / copy_gbs * 100) for ms in (synced, overlapped)]
        print(f"{name:<18}{mode:<9}{cells[0][0]:10.3f}{cells[0][1]:7.1f}%{cells[1][0]:17.3f}{cells[1][1]:7.1f}%",
              flush=True)


if __name__ == "__main__":
    main()
