"""The command line as a user meets it: help with defaults, one-line errors with exit code 2, no
files written for a bad request, resume messages, reproducible CPU defaults, the pictures' legend."""
import json
import os
import re

import cv2
import numpy as np
import pytest
import torch

from msdc_ext import cli, inference
from msdc_ext.checkpoint import synthetic_seeds
from msdc_ext.config import TrainConfig
from msdc_ext.data.datasets import held_out_seed
from msdc_ext.models import msdcnet_small
from msdc_ext.train import train

SMALL_TRAIN = ["--model", "small", "--max-disp", "32", "--crop", "64", "96", "--batch-size", "2", "--workers", "0",
               "--val-size", "0", "--no-progress", "--no-tensorboard", "--device", "cpu", "--log-every", "1"]


def run_error(capsys, argv):
    """Runs argv, which must fail: returns the one line it printed on stderr."""
    with pytest.raises(SystemExit) as exit_info:
        cli.main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


def small_checkpoint(path):
    torch.save({"model": msdcnet_small().state_dict(),
                "config": {"model": "small", "max_disp": 32, "recovery": "trilinear"}}, path)
    return str(path)


def write_pair(folder, size=(45, 70), right_size=None):
    image = (np.random.default_rng(0).random((*size, 3)) * 255).astype(np.uint8)
    right = image if right_size is None else cv2.resize(image, right_size[::-1])
    cv2.imwrite(str(folder / "left.png"), image)
    cv2.imwrite(str(folder / "right.png"), right)
    return str(folder / "left.png"), str(folder / "right.png")


def option_blocks(help_text):
    """{option: its help text} from argparse's --help output."""
    blocks, current = {}, None
    for line in help_text.splitlines():
        match = re.match(r"^  (-\S+)", line)
        if match:
            current = match.group(1).rstrip(",")
            blocks[current] = line
        elif current and line.startswith("    "):
            blocks[current] += " " + line.strip()
        else:
            current = None
    return blocks


@pytest.mark.parametrize("command", ["train", "eval", "predict", "demo", "export", "bench", "ablation"])
def test_every_option_says_its_default(command, capsys):
    with pytest.raises(SystemExit):
        cli.main([command, "--help"])
    blocks = option_blocks(capsys.readouterr().out)
    assert len(blocks) > 3
    missing = [option for option, text in blocks.items()
               if option != "-h" and "default" not in text and "(required)" not in text]
    assert not missing
    if command == "train":  # one field, one flag, and the CPU recipe as an example
        fields = [f for f in TrainConfig.__dataclass_fields__ if f != "extra"]
        assert len(blocks) == len(fields) + 3  # -h, --debug, --config


def test_train_help_shows_the_cpu_recipe(capsys):
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    assert "--model compact" in capsys.readouterr().out


def test_device_errors(capsys, tmp_path):
    left, right = write_pair(tmp_path)
    for device in ("gpu", "cpu:1", "cuda:x"):
        line = run_error(capsys, ["predict", left, right, "--out", str(tmp_path / "o"), "--device", device])
        assert line == f"python -m msdc_ext predict: device must be cpu, cuda or cuda:N, got '{device}'"
    if not torch.cuda.is_available():
        for argv in (["predict", left, right, "--out", str(tmp_path / "o")], ["demo"]):
            line = run_error(capsys, [*argv, "--device", "cuda"])
            assert re.fullmatch(rf"python -m msdc_ext {argv[0]}: device 'cuda' was asked for, but (this torch is a "
                                r"CPU-only build|no CUDA GPU is visible) .*; use --device cpu", line)
    assert not os.path.exists(tmp_path / "o")


def test_corrupt_and_foreign_checkpoints_name_the_file(capsys, tmp_path):
    left, right = write_pair(tmp_path)
    good = small_checkpoint(tmp_path / "good.pt")
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(open(good, "rb").read()[:5000])
    garbage = tmp_path / "garbage.pt"
    garbage.write_bytes(b"not a checkpoint at all")
    for path in (truncated, garbage):
        line = run_error(capsys, ["predict", left, right, "--out", str(tmp_path / "o"), "--checkpoint", str(path)])
        assert line.startswith(f"python -m msdc_ext predict: checkpoint '{path}' is corrupt, truncated or not an "
                               "msdc_ext file")
    line = run_error(capsys, ["eval", "--checkpoint", str(tmp_path)])
    assert line == f"python -m msdc_ext eval: checkpoint '{tmp_path}' is a folder, not a file"
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": 1}, foreign)
    line = run_error(capsys, ["eval", "--checkpoint", str(foreign)])
    assert line == f"python -m msdc_ext eval: '{foreign}' is not an msdc_ext checkpoint (expected 'model' and " \
                   "'config' entries)"
    unnamed = tmp_path / "unnamed.pt"
    torch.save({"model": {}, "config": {"model": "small"}}, unnamed)
    line = run_error(capsys, ["eval", "--checkpoint", str(unnamed)])
    assert line.endswith("is not an msdc_ext checkpoint (its config must name the 'model' and its 'max_disp')")

    class Payload:  # unpickling it would call print: the weights-only loader refuses it
        def __reduce__(self):
            return print, ("code ran",)

    hostile = tmp_path / "hostile.pt"
    torch.save({"model": {}, "config": {"model": "small", "max_disp": 32}, "extra": Payload()}, hostile)
    line = run_error(capsys, ["eval", "--checkpoint", str(hostile)])
    assert line == (f"python -m msdc_ext eval: checkpoint '{hostile}' holds Python objects besides tensors and plain "
                    "values; they are not loaded, since loading them could run code")
    assert "code ran" not in capsys.readouterr().out
    notes = tmp_path / "notes.txt"  # no internal detail of the unpickler after the message
    notes.write_text("not a checkpoint\n")
    assert run_error(capsys, ["eval", "--checkpoint", str(notes)]) == \
        f"python -m msdc_ext eval: checkpoint '{notes}' is corrupt, truncated or not an msdc_ext file"
    misfit = tmp_path / "misfit.pt"  # the small network's weights, labelled compact
    torch.save({"model": msdcnet_small().state_dict(), "config": {"model": "compact", "max_disp": 96}}, misfit)
    line = run_error(capsys, ["demo", "--checkpoint", str(misfit), "--out", str(tmp_path / "o")])
    assert line.startswith(f"python -m msdc_ext demo: checkpoint '{misfit}': its weights do not fit model "
                           "'compact', max_disp 96 (")
    assert "Missing key(s)" in line or "size mismatch" in line or "Unexpected key(s)" in line
    config = {"model": "small", "max_disp": 32}
    weights = msdcnet_small().state_dict()
    for name, state, message in (
            ("nontensor", {"model": {"x": 1}, "config": config}, "its 'model' entry must map names to tensors"),
            ("ema", {"model": weights, "config": config, "ema": 5}, "its 'ema' entry must map names to tensors"),
            ("seeds", {"model": weights, "config": config, "synthetic_seeds": 5},
             "its 'synthetic_seeds' must be a list of ints"),
            ("seed_names", {"model": weights, "config": config, "synthetic_seeds": ["abc"]},
             "its 'synthetic_seeds' must be a list of ints")):
        path = tmp_path / f"{name}.pt"
        torch.save(state, path)
        assert run_error(capsys, ["eval", "--checkpoint", str(path)]) == \
            f"python -m msdc_ext eval: '{path}' is not an msdc_ext checkpoint ({message})"
    odd_range = tmp_path / "odd_range.pt"
    torch.save({"model": weights, "config": {"model": "small", "max_disp": 100}}, odd_range)
    assert run_error(capsys, ["demo", "--checkpoint", str(odd_range), "--out", str(tmp_path / "o")]) == \
        (f"python -m msdc_ext demo: checkpoint '{odd_range}': max_disp must be a positive multiple of 32 (D/4 is "
         "subsampled 3 times), got 100")


def test_bundled_weights_by_name(capsys, tmp_path, monkeypatch):
    left, right = write_pair(tmp_path)
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    line = run_error(capsys, ["predict", left, right, "--out", str(tmp_path / "o"), "--checkpoint", checkpoint,
                              "--weights", "compact"])
    assert line == (f"python -m msdc_ext predict: --checkpoint {checkpoint} and --weights compact both name a "
                    "network; pass one of them")
    for flag in ("--init", "--data-root", "--out-dir"):
        line = run_error(capsys, ["train", *SMALL_TRAIN, "--steps", "1", flag, ""])
        assert line == f"python -m msdc_ext train: {flag}: expected a path, got ''"
    line = run_error(capsys, ["demo", "--checkpoint", "", "--out", str(tmp_path / "o")])
    assert line == "python -m msdc_ext demo: --checkpoint: expected the path of a checkpoint or weights file, got ''"
    monkeypatch.setitem(inference.BUNDLED_WEIGHTS, "compact", str(tmp_path / "gone.pt"))
    line = run_error(capsys, ["eval", "--weights", "compact"])
    assert line == (f"python -m msdc_ext eval: the bundled weights {tmp_path / 'gone.pt'} are missing from this "
                    "install; pass --checkpoint")
    assert not os.path.exists(tmp_path / "o")


def test_eval_takes_the_held_out_pairs_of_the_checkpoint_seed(capsys, tmp_path, monkeypatch):
    path = tmp_path / "seed1.pt"
    torch.save({"model": msdcnet_small().state_dict(),
                "config": {"model": "small", "max_disp": 32, "dataset": "synthetic", "seed": 1}}, path)
    line = run_error(capsys, ["eval", "--checkpoint", str(path), "--seed", "0"])
    assert line == ("python -m msdc_ext eval: --seed 0: its held-out pairs are the training pairs of seed 1, which "
                    "this network trained on; leave --seed out to take seed 1's held-out pairs")
    line = run_error(capsys, ["eval", "--checkpoint", str(path), "--split", "train"])
    assert line == "python -m msdc_ext eval: --split 'train': synthetic is scored on val (the pairs it trains on)"
    assert run_error(capsys, ["eval", "--checkpoint", str(path), "--split", "test"]) == \
        "python -m msdc_ext eval: --split 'test': synthetic is scored on val"
    seeds = []
    make_dataset = cli.make_dataset
    monkeypatch.setattr(cli, "make_dataset", lambda *args, **kwargs: seeds.append((kwargs["seed"], kwargs["occluded"]))
                        or make_dataset(*args, **kwargs))
    small_eval = ["--limit", "1", "--height", "64", "--width", "128", "--max-disp", "32", "--no-progress",
                  "--device", "cpu"]
    cli.main(["eval", "--checkpoint", str(path), *small_eval])
    cli.main(["eval", "--checkpoint", str(path), "--seed", "4", "--occluded", "noc", *small_eval])
    assert seeds == [(1, "occ"), (4, "noc")]  # every labelled pixel unless told noc
    printed = capsys.readouterr().out.splitlines()
    assert [line.split(":")[0] for line in printed if line.startswith("synthetic")] == \
        ["synthetic (seed 1's held-out pairs), all labelled pixels",
         "synthetic (seed 4's held-out pairs), visible pixels"]
    assert [(json.loads(line)["occluded"], json.loads(line)["seed"]) for line in printed if line.startswith("{")] == \
        [("occ", 1), ("noc", 4)]
    # a checkpoint of another dataset, or without a seed, trained on no synthetic pairs: seed 0's unless told
    assert synthetic_seeds({"config": {"dataset": "sceneflow", "seed": 1}}) == []
    assert synthetic_seeds({"config": {"model": "small"}}) == []
    assert held_out_seed([]) == 0 and held_out_seed([], 3) == 3
    # seeds 0 then 1 (a run started from the other's weights): seed 0's held-out pairs are seed 1's training pairs
    assert held_out_seed([0, 1]) == 1 and held_out_seed([1, 0]) == 1 and held_out_seed([0, 1], 5) == 5
    with pytest.raises(ValueError, match="^--seed 0: its held-out pairs are the training pairs of seed 1, which this "
                       "network trained on; leave --seed out to take seed 1's held-out pairs$"):
        held_out_seed([1, 0], 0)


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(FileNotFoundError, match="does not exist"):
        cli.main(["eval", "--checkpoint", str(tmp_path / "none.pt"), "--debug"])


def test_mismatched_image_sizes(capsys, tmp_path):
    left, right = write_pair(tmp_path, (45, 70), right_size=(45, 71))
    line = run_error(capsys, ["predict", left, right, "--out", str(tmp_path / "o"),
                              "--checkpoint", small_checkpoint(tmp_path / "s.pt")])
    assert line == (f"python -m msdc_ext predict: the left image {left} is 70x45 (WxH) but the right image {right} "
                    "is 71x45; a stereo pair has one size")


def test_config_file_errors(capsys, tmp_path):
    missing = tmp_path / "missing.yaml"
    assert run_error(capsys, ["train", "--config", str(missing)]) == \
        f"python -m msdc_ext train: config file '{missing}' cannot be read (No such file or directory)"
    broken = tmp_path / "broken.yaml"
    broken.write_text("model: [small\n")
    assert run_error(capsys, ["train", "--config", str(broken)]).startswith(
        f"python -m msdc_ext train: config file '{broken}' is not valid YAML")
    broken_json = tmp_path / "broken.json"
    broken_json.write_text("{model: small}")
    assert run_error(capsys, ["train", "--config", str(broken_json)]).startswith(
        f"python -m msdc_ext train: config file '{broken_json}' is not valid JSON")


def test_nothing_is_written_before_the_request_is_valid(capsys, tmp_path):
    out = tmp_path / "run"
    assert run_error(capsys, ["train", "--max-disp", "48", "--out-dir", str(out)]) == \
        "python -m msdc_ext train: max_disp must be a positive multiple of 32 (D/4 is subsampled 3 times), got 48"
    assert run_error(capsys, ["train", *SMALL_TRAIN, "--device", "gpu", "--out-dir", str(out)]).endswith(
        "device must be cpu, cuda or cuda:N, got 'gpu'")
    assert run_error(capsys, ["train", *SMALL_TRAIN, "--resume", str(tmp_path / "none.pt"), "--out-dir", str(out)]) \
        == f"python -m msdc_ext train: resume: checkpoint '{tmp_path / 'none.pt'}' does not exist"
    assert not out.exists()


def test_resume_says_where_it_resumed_and_when_there_is_nothing_to_do(capsys, tmp_path):
    out = str(tmp_path / "run")
    cli.main(["train", *SMALL_TRAIN, "--steps", "2", "--out-dir", out])
    capsys.readouterr()
    cli.main(["train", *SMALL_TRAIN, "--steps", "3", "--out-dir", out, "--resume", "auto"])
    printed = capsys.readouterr().out
    assert f"msdc_ext train: resumed from {out}/checkpoint.pt at step 2" in printed
    assert json.loads(printed.strip().splitlines()[-1])["final"]["step"] == 3
    cli.main(["train", *SMALL_TRAIN, "--steps", "3", "--out-dir", out, "--resume", "auto"])
    printed = capsys.readouterr().out.strip().splitlines()
    assert printed[-1] == f"msdc_ext train: {out}/checkpoint.pt is already at step 3 of --steps 3; nothing to train"
    # another network on the same folder: say what the checkpoint holds, write nothing
    line = run_error(capsys, ["train", *SMALL_TRAIN, "--max-disp", "64", "--steps", "5", "--out-dir", out,
                              "--resume", "auto"])
    assert line == (f"python -m msdc_ext train: checkpoint '{out}/checkpoint.pt' was trained with model 'small', "
                    "max_disp 32, recovery 'trilinear'; this run asks for model 'small', max_disp 64, recovery "
                    "'trilinear'")
    assert torch.load(os.path.join(out, "checkpoint.pt"), weights_only=False)["step"] == 3


def test_default_cpu_training_is_fp32_and_bitwise_reproducible(tmp_path):
    """amp defaults to auto, which is fp32 on the CPU: two identical runs with the default
    augmentation and a data worker give the same losses and weights, bit for bit."""
    runs = []
    for name in ("a", "b"):
        config = TrainConfig(out_dir=str(tmp_path / name), model="small", max_disp=32, crop=(64, 96), batch_size=2,
                             steps=6, val_size=0, workers=1, device="cpu", log_every=1, progress=False,
                             tensorboard=False, train_size=64)
        assert config.amp == "auto"
        train(config)
        losses = [json.loads(line)["loss"] for line in open(tmp_path / name / "metrics.jsonl")]
        runs.append((losses, torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)["model"]))
    (losses_a, weights_a), (losses_b, weights_b) = runs
    assert len(losses_a) == 6 and losses_a == losses_b
    assert all(torch.equal(weights_a[k], weights_b[k]) for k in weights_a)


def test_bench_small_is_quick_and_honours_amp(capsys):
    cli.main(["bench", "--small", "--device", "cpu", "--no-progress"])
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [(r["ops"], r["amp"]) for r in rows] == [("reference", "none"), ("ext", "none"), ("ext", "bf16")]
    assert all(r["size"] == [64, 128] and r["batch"] == 2 for r in rows)
    assert all(r["first_step_s"] > 0 for r in rows)  # the first warm-up step, compile included where there is one
    cli.main(["bench", "--small", "--device", "cpu", "--no-progress", "--amp", "auto", "--steps", "1"])
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [(r["ops"], r["amp"]) for r in rows] == [("reference", "none"), ("ext", "none")]


def test_predict_legend_and_the_kitti_encoding(capsys, tmp_path):
    left, right = write_pair(tmp_path)
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    cli.main(["predict", left, right, "--out", str(tmp_path / "plain"), "--checkpoint", checkpoint])
    cli.main(["predict", left, right, "--out", str(tmp_path / "legend"), "--checkpoint", checkpoint, "--legend"])
    plain = cv2.imread(str(tmp_path / "plain/disparity.png"))
    legend = cv2.imread(str(tmp_path / "legend/disparity.png"))
    assert plain.shape == (45, 70, 3) and legend.shape[0] > 45 and legend.shape[1] == 70
    assert np.array_equal(legend[:45], plain)  # the picture itself is unchanged; the scale is below it
    kitti = cv2.imread(str(tmp_path / "plain/disparity_kitti.png"), cv2.IMREAD_UNCHANGED)
    from msdc_ext.data.io import read_pfm

    np.testing.assert_allclose(kitti / 256.0, np.clip(read_pfm(str(tmp_path / "plain/disparity.pfm")), 1 / 256, None),
                               atol=1 / 512)


def test_ops_refuse_none_and_bool():
    import msdc_ext

    left = torch.randn(1, 2, 3, 4)
    with pytest.raises(TypeError, match="right must be a Tensor, got None"):
        msdc_ext.cost_volume(left, None, 4)
    for call, name in ((lambda: msdc_ext.cost_volume(left, left, True), "max_disp"),
                       (lambda: msdc_ext.gwc_volume(left, left, 4, True), "groups"),
                       (lambda: msdc_ext.upsample_soft_argmin(left, True), "scale")):
        with pytest.raises(TypeError, match=f"{name} must be an int, got the bool True"):
            call()
    assert msdc_ext.cost_volume(left, left, 9).shape == (1, 4, 9, 3, 4)  # D > W: allowed, and zero beyond W


def test_bench_inference_small(capsys):
    cli.main(["bench", "--inference", "--small", "--device", "cpu", "--steps", "1"])
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert lines[0]["paper_seconds"]["MSDC-Net, KITTI 1248x384"] == 0.7
    assert [(r["path"], r["size"]) for r in lines[1:]] == [("eager fp32", [64, 128])] and lines[1]["ms"] > 0
    assert lines[1]["seconds"] > lines[1]["ms"] / 1e3  # the row's wall time spans its timed call
    cli.main(["bench", "--inference", "--small", "--device", "cpu", "--steps", "1", "--sizes", "32x64", "64X32"])
    lines = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [r["size"] for r in lines[1:]] == [[32, 64], [64, 32]]


def test_bench_sizes_are_checked(capsys):
    for size in ("384", "0x64", "32x64x2", "axb"):
        assert run_error(capsys, ["bench", "--inference", "--sizes", size]) == (
            "python -m msdc_ext bench: argument --sizes: expected HxW, two positive integers such as 384x1248, got "
            f"{size!r}")
    assert run_error(capsys, ["bench", "--small", "--sizes", "32x64", "--device", "cpu"]) == (
        "python -m msdc_ext bench: --sizes: the image sizes of --inference, which was not given; the training step "
        "takes --height and --width")
    assert run_error(capsys, ["bench", "--inference", "--small", "--device", "cpu", "--batch", "4", "--height", "96",
                              "--amp", "bf16"]) == (
        "python -m msdc_ext bench: --batch, --height, --amp: the training step's options; --inference takes --sizes "
        "and times each precision of its own")
    assert run_error(capsys, ["bench", "--inference", "--small", "--device", "cpu", "--warmup", "0"]) == (
        "python -m msdc_ext bench: --warmup 0: --inference needs an untimed run first (the compiled paths compile in "
        "it)")


def test_reduced_precision_on_the_cpu_is_refused_before_any_work(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "_load", lambda *args: pytest.fail("the network was loaded"))
    left, right = write_pair(tmp_path)
    for amp in ("fp16", "bf16"):
        for argv in (["predict", left, right, "--out", str(tmp_path / "o")], ["demo", "--out", str(tmp_path / "o")],
                     ["eval"]):
            line = run_error(capsys, [*argv, "--device", "cpu", "--amp", amp])
            assert line == (f"python -m msdc_ext {argv[0]}: --amp {amp} on the CPU: PyTorch's CPU {amp} is many times "
                            "slower than fp32 here, and neither reproducible nor stable; use --amp none or auto (fp32 "
                            "on the CPU)")
        assert run_error(capsys, ["train", *SMALL_TRAIN, "--amp", amp, "--out-dir", str(tmp_path / "run")]).endswith(
            "neither reproducible nor stable; use --amp none or auto (fp32 on the CPU)")
    assert not (tmp_path / "o").exists() and not (tmp_path / "run").exists()


def test_an_output_folder_that_cannot_be_written_is_refused_before_the_network_runs(capsys, tmp_path, monkeypatch):
    monkeypatch.setattr(cli, "predict_disparity", lambda *args: pytest.fail("the network ran"))
    left, right = write_pair(tmp_path)
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    blocker = tmp_path / "file"
    blocker.write_text("a file where a folder is asked for")
    for argv in (["predict", left, right, "--checkpoint", checkpoint], ["demo", "--checkpoint", checkpoint]):
        for out, reason in ((blocker, "File exists"), (blocker / "sub", "Not a directory")):
            assert run_error(capsys, [*argv, "--out", str(out)]) == \
                f"python -m msdc_ext {argv[0]}: --out {out}: cannot write a file there ({reason})"
    assert run_error(capsys, ["train", *SMALL_TRAIN, "--steps", "1", "--out-dir", str(blocker / "run")]) == \
        f"python -m msdc_ext train: --out-dir {blocker / 'run'}: cannot write a file there (Not a directory)"


def test_a_damaged_image_is_one_line_without_the_decoders_noise(capfd, tmp_path):
    left, right = write_pair(tmp_path, (200, 300))
    data = open(left, "rb").read()
    truncated = tmp_path / "truncated.png"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["predict", str(truncated), right, "--out", str(tmp_path / "o")])
    assert exit_info.value.code == 2
    assert capfd.readouterr().err.splitlines() == [f"python -m msdc_ext predict: {truncated}: not a readable image"]


@pytest.mark.parametrize("argv, flag, expected", [
    (["bench", "--small", "--steps", "0"], "--steps", "a positive integer, got 0"),
    (["bench", "--small", "--batch", "0"], "--batch", "a positive integer, got 0"),
    (["bench", "--small", "--warmup", "-1"], "--warmup", "an integer >= 0, got -1"),
    (["bench", "--small", "--height", "100"], "--height", "a positive multiple of 32, got 100"),
    (["bench", "--small", "--steps", "two"], "--steps", "a positive integer, got 'two'"),
    (["eval", "--limit", "0"], "--limit", "a positive integer, got 0"),
    (["eval", "--width", "-5"], "--width", "a positive integer, got -5"),
    (["eval", "--seed", "-1"], "--seed", "an integer >= 0, got -1"),
    (["ablation", "--steps", "0"], "--steps", "a positive integer, got 0"),
    (["ablation", "--time-limit", "-3"], "--time-limit", "a positive finite number, got -3"),
    (["ablation", "--steps", "5", "--crop", "30", "64"], "--crop", "a positive multiple of 32, got 30"),
    (["ablation", "--steps", "5", "--eval-size", "0", "64"], "--eval-size", "a positive integer, got 0"),
    (["ablation", "--steps", "5", "--batch-size", "0"], "--batch-size", "a positive integer, got 0"),
    (["ablation", "--steps", "5", "--lr", "nan"], "--lr", "a positive finite number, got nan"),
])
def test_numeric_flags_are_range_checked_when_parsed(capsys, argv, flag, expected):
    assert run_error(capsys, argv) == f"python -m msdc_ext {argv[0]}: argument {flag}: expected {expected}"


def test_long_work_says_what_runs(capsys, tmp_path):
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    cli.main(["demo", "--checkpoint", checkpoint, "--device", "cpu", "--out", str(tmp_path / "demo")])
    assert capsys.readouterr().err.startswith("python -m msdc_ext demo: running the network on Middlebury Motorcycle "
                                              "(741x500) on cpu")
    cli.main(["train", *SMALL_TRAIN, "--steps", "2", "--val-size", "2", "--out-dir", str(tmp_path / "run")])
    assert "msdc_ext train: validating on 2 pairs at step 2" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        cli.main(["train", "--help"])
    epilog = " ".join(capsys.readouterr().out.split())
    assert "When --steps is reached" in epilog and "exits with 130 (SIGINT) or 143 (SIGTERM)" in epilog


def test_the_shift_test_reports_the_signed_error_per_disparity(capsys, tmp_path):
    checkpoint = small_checkpoint(tmp_path / "s.pt")
    cli.main(["eval", "--shift-test", "--checkpoint", checkpoint, "--shifts", "2", "7.5", "--no-progress",
              "--device", "cpu"])  # the small network searches 0-32 px
    lines = capsys.readouterr().out.strip().splitlines()
    assert lines[0].startswith("shift test: motorcycle_left, retina shifted by d px")
    assert re.fullmatch(r"  d 2 px: median [+-]\d+\.\d{3} px  mean [+-]\d+\.\d{3} px  >1px \d+\.\d\d %  "
                        r"\(\d+ px\)", lines[1])
    rows = json.loads(lines[-1])["shift_test"]
    assert [row["d"] for row in rows] == [2.0, 7.5]
    # 384x640 crops less a 32 px margin, and d + 32 px on the left
    assert rows[0]["photographs"]["retina"]["pixels"] == (384 - 64) * (640 - 32 - 34)
    assert rows[1]["pixels"] == 2 * (384 - 64) * (640 - 32 - 40)
    for argv, message in ((["--shifts", "2"], "--shifts: the disparities of --shift-test, which was not given"),
                          (["--shift-test", "--dataset", "kitti2015"], "--shift-test scores shifted photographs"),
                          (["--shift-test", "--shifts", "500"], "--shifts: expected disparities between 0 and 400"),
                          (["--shift-test", "--shifts", "40"], "--shifts: 40 px is beyond the 0-32 px the network"),
                          (["--shift-test", "--limit", "2"], "--limit: the shift test scores its two photographs"),
                          (["--shift-test", "--height", "64"], "--height and --width: the synthetic pairs' size; the "
                                                               "shift test crops"),
                          (["--shift-test", "--split", "val"], "--split: the shift test scores its photographs"),
                          (["--data-root", "/data"], "--data-root: the synthetic pairs are rendered, not read"),
                          (["--dataset", "kitti2015", "--data-root", "/data", "--width", "64"],
                           "--height and --width: the synthetic pairs' size; dataset 'kitti2015' is scored")):
        assert message in run_error(capsys, ["eval", "--checkpoint", checkpoint, *argv])


def test_the_shifted_pairs_are_exact_for_whole_disparities_and_cubic_between():
    from msdc_ext.data.datasets import shift_test_photographs, shifted_pair

    photographs = shift_test_photographs(64, 96)
    assert list(photographs) == ["motorcycle_left", "retina"]
    image = photographs["retina"]
    left, right = shifted_pair(image, 7)
    assert torch.equal(left, image) and torch.equal(right[..., :-7], image[..., 7:])
    ramp = torch.linspace(0, 0.9, 96).expand(3, 64, 96).contiguous()  # cubic convolution keeps a linear ramp
    _, shifted = shifted_pair(ramp, 7.5)
    torch.testing.assert_close(shifted[..., :-9], ramp[..., :-9] + 7.5 * 0.9 / 95, rtol=0, atol=1e-6)


def test_band_limited_noise_holds_one_frequency_and_the_shift_test_takes_it(tmp_path):
    from msdc_ext.data.datasets import band_limited_noise
    from msdc_ext.inference import load_network, shift_test

    image = band_limited_noise(0.1, 64, 128, seed=3)
    assert image.shape == (3, 64, 128) and image.dtype == torch.float32 and 0 <= image.min() <= image.max() <= 1
    assert torch.equal(image, band_limited_noise(0.1, 64, 128, seed=3))
    power = torch.fft.rfft2(image - image.mean((1, 2), keepdim=True)).abs().square().sum(0)
    radius = (torch.fft.fftfreq(64)[:, None].square() + torch.fft.rfftfreq(128)[None, :].square()).sqrt()
    in_band = power[(radius > 0.1 / 1.4) & (radius < 0.1 * 1.4)].sum()
    assert in_band > 0.95 * power.sum()  # only the clipping at 0 and 1 leaks
    for bad in (0, 0.36, -0.1):
        with pytest.raises(ValueError, match=rf"frequency must lie in \(0, 0.357\] cycles/px, got {bad}"):
            band_limited_noise(bad)
    with pytest.raises(ValueError, match="frequency 0.001 cycles/px is too low for a 128x64"):
        band_limited_noise(0.001, 64, 128)
    model, *_ = load_network(small_checkpoint(tmp_path / "s.pt"))
    rows = shift_test(model, "cpu", disparities=[3], images={"noise": band_limited_noise(0.1, 96, 128)})
    assert list(rows[0]["photographs"]) == ["noise"] and rows[0]["pixels"] == (96 - 64) * (128 - 32 - 35)
    with pytest.raises(ValueError, match="images: flat is 64 px high, which leaves no interior inside the 32 px"):
        shift_test(model, "cpu", disparities=[3], images={"flat": band_limited_noise(0.1, 64, 128)})
