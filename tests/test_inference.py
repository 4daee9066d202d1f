"""How predict, eval and demo run the network: compiled with CUDA graphs on CUDA by default, eager on the CPU,
and the same disparities either way."""
import pytest
import torch
from test_cli import small_checkpoint, write_pair

from msdc_ext import cli
from msdc_ext.benchmark import inference_latency, inference_pair
from msdc_ext.inference import BUNDLED_WEIGHTS, compile_for_inference, load_checkpoint, predict_disparity


@pytest.fixture
def compiles(monkeypatch):
    """torch.compile recorded instead of run: the list of the modes it was called with."""
    modes = []

    def fake_compile(model, mode=None):
        modes.append(mode)
        return model

    monkeypatch.setattr(torch, "compile", fake_compile)
    return modes


def test_the_network_compiles_on_cuda_by_default_and_on_the_cpu_only_when_asked(compiles):
    model = torch.nn.Identity()
    assert compile_for_inference(model, "cpu") is model and compile_for_inference(model, "cpu", False) is model
    assert compiles == []
    assert compile_for_inference(model, "cpu", True) is model and compiles == [None]  # Inductor's C++ kernels
    assert compile_for_inference(model, torch.device("cuda", 0), False) is model and compiles == [None]
    assert compile_for_inference(model, "cuda") is model and compiles == [None, "reduce-overhead"]


def test_predict_and_eval_take_the_compile_flag(compiles, capsys, tmp_path):
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    left, right = write_pair(tmp_path)
    predict = ["predict", left, right, "--checkpoint", checkpoint, "--out", str(tmp_path / "o"), "--device", "cpu"]
    cli.main(predict)
    assert compiles == []
    cli.main([*predict, "--compile"])
    assert compiles == [None]
    assert "the first pair of a size takes about a minute" in capsys.readouterr().err
    cli.main(["eval", "--checkpoint", checkpoint, "--limit", "1", "--height", "64", "--width", "128",
              "--device", "cpu", "--compile", "--no-progress"])
    assert compiles == [None, None]
    assert cli.build_parser().parse_args(["demo", "--no-compile"]).compile is False  # the same _load as predict's


def test_a_prediction_is_the_callers_own_tensor():
    """A CUDA-graph replay writes each output into the same memory: predict_disparity hands back a copy."""
    output = torch.zeros(1, 64, 64)
    disparity = predict_disparity(lambda left, right: output, torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64))
    output.fill_(7)
    assert disparity.abs().max() == 0


def test_bench_inference_compares_each_path_with_the_first():
    pair = inference_pair(64, 128)
    reference_row, reference = inference_latency("cpu", 64, 128, "eager fp32", 1, 1, pair=pair)
    assert reference.shape == (1, 64, 128) and "max_difference_px" not in reference_row
    row, disparity = inference_latency("cpu", 64, 128, "eager fp32", 1, 1, pair=pair, reference=reference)
    assert row["max_difference_px"] == row["mean_difference_px"] == 0 and torch.equal(disparity, reference)
    assert 0 < reference.mean() < 192  # the bundled weights on a synthetic pair, not a random network


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_the_compiled_cuda_graph_path_gives_eagers_disparities():
    model = load_checkpoint(BUNDLED_WEIGHTS["paper"], "cuda")[0]
    compiled = compile_for_inference(model, "cuda")
    pairs = [inference_pair(256, 512), inference_pair(256, 512, small=True)]  # a synthetic pair, then noise
    eager = {amp: [predict_disparity(model, left.cuda(), right.cuda(), amp) for left, right in pairs]
             for amp in ("none", "bf16")}
    for _ in range(3):  # warm-up, record, replay
        replayed = [predict_disparity(compiled, left.cuda(), right.cuda(), "bf16") for left, right in pairs]
    for got, bf16, fp32 in zip(replayed, eager["bf16"], eager["none"]):
        assert (got - bf16).abs().mean() < 0.05  # the same precision: Inductor's kernels against eager's
        assert (got - fp32).abs().mean() < 0.25  # bf16 against fp32: the costs rounded to 8 bits of mantissa
    assert not torch.equal(replayed[0], replayed[1])  # each call's output is its own, not the graph's buffer
