"""How predict, eval and demo run the network: compiled with CUDA graphs on CUDA by default, eager on the CPU,
and the same disparities either way."""
import argparse

import pytest
import torch
from test_cli import small_checkpoint, write_pair

from msdc_ext import cli
from msdc_ext.benchmark import inference_latency, inference_pair
from msdc_ext.data.datasets import make_dataset
from msdc_ext.data.synthetic import SyntheticConfig
from msdc_ext.inference import BUNDLED_WEIGHTS, compile_for_inference, load_checkpoint, predict_disparity
from msdc_ext.models import msdcnet_small
from msdc_ext.runtime import Autocast, resolve_amp


@pytest.fixture
def compiles(monkeypatch):
    """torch.compile recorded instead of run: the list of the modes it was called with."""
    modes = []

    def fake_compile(model, mode=None):
        modes.append(mode)
        return model

    monkeypatch.setattr(torch, "compile", fake_compile)
    return modes


def test_the_network_compiles_when_asked_with_cuda_graphs_on_cuda(compiles):
    model = msdcnet_small()
    assert compile_for_inference(model, "cpu", "none", False) is model
    assert compiles == []
    compiled = compile_for_inference(model, "cpu", "none", True)
    assert compiles == [None] and compiled.module is model  # Inductor's C++ kernels, the autocast inside
    assert compiled.max_disp == model.max_disp  # the network's attributes
    assert compile_for_inference(model, torch.device("cuda", 0), "fp16", False) is model and compiles == [None]
    compiled = compile_for_inference(model, "cuda", "fp16", True)
    assert compiles == [None, "reduce-overhead"] and (compiled.device_type, compiled.amp) == ("cuda", "fp16")


def test_the_autocast_wrapper_gives_each_precision_eager_and_compiled():
    """runtime.Autocast: the module's output in the wrapper's dtype, eager and compiled, and the module's attributes
    through it. (That a compile under bf16 is not served for fp16, as torch 2.11's AOTAutograd cache did with the
    autocast around the call, shows only on CUDA with that torch: the CUDA test below.)"""
    layer = torch.nn.Linear(8, 8)
    x = torch.randn(4, 8)
    for amp, dtype in (("bf16", torch.bfloat16), ("fp16", torch.float16), ("none", torch.float32)):
        eager = Autocast(layer, "cpu", amp)
        assert eager(x).dtype == dtype and eager.in_features == 8
        torch._dynamo.reset()
        compiled = torch.compile(Autocast(layer, "cpu", amp), fullgraph=True)
        assert compiled(x).dtype == dtype
        torch.testing.assert_close(compiled(x), eager(x))


def test_predict_and_eval_take_the_compile_flag(compiles, capsys, tmp_path):
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    left, right = write_pair(tmp_path)
    predict = ["predict", left, right, "--checkpoint", checkpoint, "--out", str(tmp_path / "o"), "--device", "cpu"]
    cli.main(predict)
    assert compiles == []
    cli.main([*predict, "--compile"])
    assert compiles == [None]
    assert "the first pair of a size takes about a minute" in capsys.readouterr().err
    evaluate = ["eval", "--checkpoint", checkpoint, "--limit", "1", "--height", "64", "--width", "128",
                "--device", "cpu", "--no-progress"]
    cli.main(evaluate)
    assert compiles == [None]  # eval compiles by default on CUDA only
    cli.main([*evaluate, "--compile"])
    assert compiles == [None, None]
    assert "running the network on 1 pairs on cpu (compiled" in capsys.readouterr().err


def test_one_pair_runs_eager_on_cuda_unless_asked_and_many_compile(monkeypatch, tmp_path):
    """On CUDA, predict and demo run one pair, where a compile would not pay, eager; eval's many pairs compile.
    Each command stops where it would compile (no GPU needed)."""
    asked = []

    def stop(model, device, amp, compile):
        asked.append((compile, amp))
        raise RuntimeError("stopped at the compile")

    monkeypatch.setattr(cli, "resolve_device", lambda name: torch.device("cuda", 0))
    monkeypatch.setattr(cli, "load_network", lambda *args: (torch.nn.Identity(), {}, []))
    monkeypatch.setattr(cli, "compile_for_inference", stop)
    left, right = write_pair(tmp_path)
    for argv in (["predict", left, right, "--out", str(tmp_path / "o")], ["demo", "--out", str(tmp_path / "d")],
                 ["eval"], ["predict", left, right, "--out", str(tmp_path / "o"), "--compile"],
                 ["eval", "--no-compile"], ["eval", "--shift-test"]):
        with pytest.raises(SystemExit):
            cli.main(argv)
    assert asked == [(False, "fp16"), (False, "fp16"), (True, "fp16"), (True, "fp16"), (False, "fp16"),
                     (True, "fp16")]


def test_a_prediction_is_the_callers_own_tensor():
    """A CUDA-graph replay writes each output into the same memory: predict_disparity hands back a copy."""
    output = torch.zeros(1, 64, 64)
    disparity = predict_disparity(lambda left, right: output, torch.zeros(1, 3, 64, 64), torch.zeros(1, 3, 64, 64))
    output.fill_(7)
    assert disparity.abs().max() == 0


def test_predict_disparity_checks_its_inputs_before_padding():
    """Padded to the multiple, views of 40x50 and 40x60 would look alike to the network."""
    model = msdcnet_small().eval()
    with pytest.raises(ValueError, match=r"got \(1, 3, 40, 50\) and \(1, 3, 40, 60\)"):
        predict_disparity(model, torch.rand(1, 3, 40, 50), torch.rand(1, 3, 40, 60))
    with pytest.raises(ValueError, match=r"got \(3, 40, 50\) and \(3, 40, 50\)"):
        predict_disparity(model, torch.rand(3, 40, 50), torch.rand(3, 40, 50))
    with pytest.raises(ValueError, match="amp must be a resolved mode, one of bf16, fp16, none, got 'auto'"):
        predict_disparity(model, torch.rand(1, 3, 40, 50), torch.rand(1, 3, 40, 50), amp="auto")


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
    """predict's default on CUDA (fp16, compiled, CUDA graphs) against eager fp16 and fp32, on two held-out pairs,
    after a compile of the same network in bf16: each keeps its own precision."""
    model = load_checkpoint(BUNDLED_WEIGHTS["paper"], "cuda")[0]
    pairs = make_dataset("synthetic", split="val", synthetic=SyntheticConfig(height=256, width=512), size=2)
    pairs = [(left[None].cuda(), right[None].cuda()) for left, right, *_ in pairs]
    eager = {amp: [predict_disparity(model, left, right, amp) for left, right in pairs] for amp in ("none", "fp16")}
    replayed = {}
    for amp in ("bf16", "fp16"):
        compiled = compile_for_inference(model, "cuda", amp, True)
        for _ in range(3):  # warm-up, record, replay
            replayed[amp] = [predict_disparity(compiled, left, right, amp) for left, right in pairs]
    for got, bf16, fp16, fp32 in zip(replayed["fp16"], replayed["bf16"], eager["fp16"], eager["none"]):
        assert (got - fp16).abs().mean() < 0.05  # Inductor's fp16 kernels against eager's, not bf16's
        assert (got - fp32).abs().mean() < 0.05
        assert (bf16 - fp16).abs().mean() > 0.01  # bf16's own graph: its 8-bit mantissa moves the disparities
    assert (replayed["fp16"][0] - replayed["fp16"][1]).abs().mean() > 1  # each call's output is its own


def test_auto_precision_is_fp16_for_inference_and_bf16_for_training_on_cuda():
    cuda = torch.device("cuda", 0)  # resolve_amp only names the mode: no GPU needed
    assert resolve_amp("auto", cuda, inference=True) == "fp16" and resolve_amp("auto", cuda) == "bf16"
    assert resolve_amp("auto", "cpu", inference=True) == resolve_amp("auto", "cpu") == "none"
    for command in ("predict", "eval", "demo"):
        amp = cli.build_parser().parse_args([command, "x", "y", "--out", "o"] if command == "predict" else [command])
        assert amp.amp == "auto"
    parser = cli.build_parser()
    for command, expected in (("predict", "auto is fp16 on CUDA"), ("train", "auto is bf16 on CUDA")):
        helps = [action.help for action in _subcommand(parser, command)._actions if "--amp" in action.option_strings]
        assert len(helps) == 1 and expected in helps[0], (command, helps)


def _subcommand(parser, name):
    """The argparse parser of one subcommand of python -m msdc_ext."""
    commands = next(action for action in parser._actions if isinstance(action, argparse._SubParsersAction))
    return commands.choices[name]
