"""Where gwc_volume's forward+backward time goes, at GwcNet's shape (B8 C320 G40 D48 64x128, fp32).

bench_ops.py times the op as a user calls it: autograd, one synchronized call per sample. This
splits that figure: the same fwd+bwd through autograd, through the raw ops (no autograd), and
replayed from a CUDA graph (GPU time alone), each timed synchronized per call and back to back
(30 calls between two events, so the CPU runs ahead as in training). % copy is against a
device-to-device copy in the same run.

    python benchmarks/bench_gwc_timing.py             # the table
    ncu -k regex:gwc --launch-skip 2 --launch-count 2 python benchmarks/bench_gwc_timing.py --profile
"""
import argparse
import statistics

import torch

import msdc_ext

B, C, G, D, H, W = 8, 320, 40, 48, 64, 128


def synced_ms(run, sets, repeats=50):
    for i in range(5):
        run(i % sets)
    torch.cuda.synchronize()
    times = []
    for i in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        run(i % sets)
        end.record()
        end.synchronize()
        times.append(start.elapsed_time(end))
    return statistics.median(times)


def back_to_back_ms(run, sets, repeats=30):
    for i in range(5):
        run(i % sets)
    torch.cuda.synchronize()
    start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
    start.record()
    for i in range(repeats):
        run(i % sets)
    end.record()
    end.synchronize()
    return start.elapsed_time(end) / repeats


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--profile", action="store_true", help="two fwd+bwd calls and exit (for ncu)")
    args = parser.parse_args()
    device = torch.device("cuda")
    sets = 1 if args.profile else 3  # 3 rotated input sets of 168 MB: none stays in L2
    inputs = [tuple(torch.randn(B, C, H, W, device=device).requires_grad_() for _ in range(2)) for _ in range(sets)]
    upstream = [torch.ones(B, G, D, H, W, device=device) for _ in range(sets)]

    def autograd_fwd_bwd(i):
        left, right = inputs[i]
        torch.autograd.grad(msdc_ext.gwc_volume(left, right, D, G), (left, right), upstream[i])

    if args.profile:
        for _ in range(2):
            autograd_fwd_bwd(0)
        torch.cuda.synchronize()
        return

    def raw_fwd(i):
        left, right = (t.detach() for t in inputs[i])
        torch.ops.msdc_ext.gwc_volume(left, right, D, G)

    def raw_bwd(i):
        left, right = (t.detach() for t in inputs[i])
        torch.ops.msdc_ext._gwc_volume_backward(upstream[i], left, right)

    def raw_fwd_bwd(i):
        raw_fwd(i)
        raw_bwd(i)

    graphs = []
    for i in range(sets):
        side = torch.cuda.Stream()  # warm up off the capture stream, as torch.cuda.graphs asks
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side):
            raw_fwd_bwd(i)
        torch.cuda.current_stream().wait_stream(side)
        graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(graph):
            raw_fwd_bwd(i)
        graphs.append(graph)

    feature, volume = B * C * H * W * 4, B * G * D * H * W * 4
    nbytes = {"fwd": 2 * feature + volume, "bwd": volume + 4 * feature}
    nbytes["fwd+bwd"] = nbytes["fwd"] + nbytes["bwd"]
    source = torch.empty(nbytes["fwd"] // 4, device=device).uniform_()
    target = torch.empty_like(source)
    copy_gbs = 2 * nbytes["fwd"] / synced_ms(lambda i: target.copy_(source), 1) / 1e6
    print(f"# {torch.cuda.get_device_name(device)}, torch {torch.__version__}, msdc_ext {msdc_ext.__file__}, "
          f"copy {copy_gbs:.0f} GB/s")
    print(f"{'path':<18}{'mode':<9}{'synced ms':>10}{'% copy':>8}{'back-to-back ms':>17}{'% copy':>8}")
    for name, run, mode in [("autograd", autograd_fwd_bwd, "fwd+bwd"), ("raw ops", raw_fwd_bwd, "fwd+bwd"),
                            ("CUDA graph", lambda i: graphs[i].replay(), "fwd+bwd"),
                            ("raw ops", raw_fwd, "fwd"), ("raw ops", raw_bwd, "bwd")]:
        cells = []
        for timer in (synced_ms, back_to_back_ms):
            ms = timer(run, sets)
            cells += [ms, nbytes[mode] / ms / 1e6 / copy_gbs * 100]
        print(f"{name:<18}{mode:<9}{cells[0]:10.3f}{cells[1]:7.1f}%{cells[2]:17.3f}{cells[3]:7.1f}%", flush=True)


if __name__ == "__main__":
    main()
