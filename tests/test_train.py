"""The training loop on small configs: trains, resumes exactly, evaluates, reads config files,
runs under torchrun with two gloo processes; and the eval / predict command lines."""
import argparse
import dataclasses
import itertools
import json
import math
import os
import re
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
import torch

from msdc_ext import cli
from msdc_ext import train as training
from msdc_ext.checkpoint import export_weights, read_checkpoint, synthetic_seeds
from msdc_ext.config import TrainConfig, as_saved_now
from msdc_ext.data import io
from msdc_ext.data.datasets import DATASETS, held_out_seed, scored_split
from msdc_ext.data.synthetic import SyntheticConfig
from msdc_ext.inference import load_checkpoint, load_network, predict_disparity
from msdc_ext.train import ShardedShuffle, WeightAverage, train, training_datasets, training_loader

# on the CPU even where CUDA is present: the resume test compares weights bitwise
SMALL = dict(device="cpu", model="small", max_disp=32, crop=(64, 96), batch_size=2, val_size=2, workers=0, amp="none",
             log_every=1, eval_every=2, checkpoint_every=2, image_every=2, progress=False, train_size=64)


def small_config(tmp_path, name="run", **overrides):
    return TrainConfig(out_dir=str(tmp_path / name), **{**SMALL, **overrides})


def weights(path):
    return torch.load(path, weights_only=False)["model"]


def test_trains_logs_checkpoints_and_evaluates(tmp_path):
    config = small_config(tmp_path, steps=4)
    result = train(config)
    out = tmp_path / "run"
    assert {"checkpoint.pt", "config.json", "metrics.jsonl"} <= set(os.listdir(out))
    assert not [f for f in os.listdir(out) if ".tmp" in f]  # the atomic write left no temporary
    lines = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [line["step"] for line in lines if line["kind"] == "train"] == [1, 2, 3, 4]
    val = [line for line in lines if line["kind"] == "val"]
    assert [line["step"] for line in val] == [2, 4] and val[0]["pixels"] > 0
    assert np.isfinite(result["loss"]) and "val_bad_3" in result
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["step"] == 4 and {"model", "optimizer", "scaler", "rng", "config"} <= set(state)
    model, saved = load_checkpoint(str(out / "checkpoint.pt"))
    assert saved["model"] == "small" and not model.training


def test_resume_repeats_the_uninterrupted_run(tmp_path):
    train(small_config(tmp_path, "straight", steps=4))
    train(small_config(tmp_path, "split", steps=2))
    train(small_config(tmp_path, "split", steps=4, resume="auto"))
    straight, split = weights(tmp_path / "straight/checkpoint.pt"), weights(tmp_path / "split/checkpoint.pt")
    assert straight.keys() == split.keys()
    for key in straight:
        assert torch.equal(straight[key], split[key]), key
    with pytest.raises(FileNotFoundError, match="does not exist"):
        train(small_config(tmp_path, "other", steps=2, resume=str(tmp_path / "missing.pt")))
    weights_file = tmp_path / "weights.pt"
    export_weights(str(tmp_path / "straight/checkpoint.pt"), str(weights_file))
    with pytest.raises(ValueError, match="is a weights file, without the training state to resume; --init starts"):
        train(small_config(tmp_path, "from_weights", steps=6, resume=str(weights_file)))
    # a run started into a folder that holds another's checkpoint, without --resume auto, would write over it
    before = (tmp_path / "split/checkpoint.pt").read_bytes()
    for resume in ("", str(tmp_path / "straight/checkpoint.pt")):
        with pytest.raises(FileExistsError, match="already holds a run's checkpoint.pt; --resume auto goes on"):
            train(small_config(tmp_path, "split", steps=6, resume=resume))
    assert (tmp_path / "split/checkpoint.pt").read_bytes() == before


def test_the_weight_average_follows_each_step_and_resumes_bitwise(tmp_path):
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    average = WeightAverage(model, 0.75)
    before = {k: v.clone() for k, v in average.model.state_dict().items()}
    with torch.no_grad():
        model[0].weight.add_(1.0)
    model.train()
    model(torch.randn(4, 3))  # moves BatchNorm's statistics and its step count
    average.update()
    now = model.state_dict()
    for key, value in average.model.state_dict().items():
        want = 0.75 * before[key] + 0.25 * now[key] if value.is_floating_point() else now[key]
        torch.testing.assert_close(value, want, rtol=0, atol=1e-7)
    assert not any(p.requires_grad for p in average.model.parameters())
    # a run split by a resume keeps the same average as one without, and export_weights ships the average
    train(small_config(tmp_path, "straight", steps=4, ema_decay=0.5))
    train(small_config(tmp_path, "split", steps=2, ema_decay=0.5))
    train(small_config(tmp_path, "split", steps=4, ema_decay=0.5, resume="auto"))
    straight = torch.load(tmp_path / "straight/checkpoint.pt", weights_only=False)
    split = torch.load(tmp_path / "split/checkpoint.pt", weights_only=False)
    assert straight["ema"].keys() == split["ema"].keys() == straight["model"].keys()
    for key in straight["ema"]:
        assert torch.equal(straight["ema"][key], split["ema"][key]), key
    assert any(not torch.equal(straight["ema"][k], straight["model"][k]) for k in straight["ema"]
               if straight["ema"][k].is_floating_point())
    export_weights(str(tmp_path / "straight/checkpoint.pt"), str(tmp_path / "shipped.pt"))
    shipped = weights(tmp_path / "shipped.pt")
    for key, value in straight["ema"].items():
        assert torch.equal(shipped[key], value.half() if value.is_floating_point() else value), key
    loaded, _ = load_checkpoint(str(tmp_path / "straight/checkpoint.pt"))  # eval and predict score the average
    for key, value in loaded.state_dict().items():
        assert torch.equal(value, straight["ema"][key]), key
    with pytest.raises(ValueError, match=r"ema_decay must be in \[0, 1\), got 1.0"):
        TrainConfig(ema_decay=1.0)


def test_resume_with_a_data_worker_repeats_the_uninterrupted_run(tmp_path):
    """Each pair's augmentation is seeded by its place in the stream, so a worker process (whose
    RNG restarts with every run) changes nothing."""
    common = dict(workers=1, photometric=True, eraser_prob=0.5, vertical_shift=1.0, flip_prob=0.5)
    train(small_config(tmp_path, "straight", steps=4, **common))
    train(small_config(tmp_path, "split", steps=2, **common))
    train(small_config(tmp_path, "split", steps=4, resume="auto", **common))
    straight, split = weights(tmp_path / "straight/checkpoint.pt"), weights(tmp_path / "split/checkpoint.pt")
    assert all(torch.equal(straight[key], split[key]) for key in straight)
    with pytest.raises(ValueError, match=r"another data stream \(batch_size 2 -> 4\)"):
        train(small_config(tmp_path, "split", steps=6, resume="auto", batch_size=4, **common))


def test_the_training_loader_replays_the_stream_from_any_step_with_any_worker_count(tmp_path):
    def batches(step, count, workers):
        config = small_config(tmp_path, "loader", workers=workers, eraser_prob=0.5, vertical_shift=1.0)
        train_set, _ = training_datasets(config)
        loader = iter(training_loader(train_set, config, step=step))
        return [next(loader) for _ in range(count)]

    # worker processes render on one thread each, so any number of them gives the same bits
    straight, resumed = batches(0, 3, workers=1), batches(2, 1, workers=2)
    assert all(torch.equal(a, b) for a, b in zip(straight[2], resumed[0]))
    assert not torch.equal(straight[0][0], straight[1][0])


def test_a_checkpoint_loads_with_the_fused_stem(tmp_path):
    """However it trained, a checkpoint loads with the first 3D conv fused: the same network and disparities."""
    from msdc_ext.models import msdcnet_small

    torch.manual_seed(0)
    model = msdcnet_small().double().eval()
    torch.save({"model": model.state_dict(), "config": {"model": "small", "max_disp": 32, "fused_stem": False}},
               tmp_path / "s.pt")
    loaded, config = load_checkpoint(str(tmp_path / "s.pt"))
    assert loaded.fused_stem and not model.fused_stem and config["fused_stem"] is False
    left, right = torch.rand(2, 1, 3, 64, 96, dtype=torch.float64)
    torch.testing.assert_close(predict_disparity(loaded.double(), left, right), predict_disparity(model, left, right))


def test_a_resume_takes_this_device_s_adam(tmp_path):
    """A checkpoint written by CUDA's fused Adam resumes on the CPU with the CPU's, and the other way round."""
    train(small_config(tmp_path, steps=1, val_size=0))
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    assert state["optimizer"]["param_groups"][0]["fused"] is False
    for group in state["optimizer"]["param_groups"]:
        group["fused"] = True
    torch.save(state, path)
    train(small_config(tmp_path, steps=2, val_size=0, resume="auto"))
    assert torch.load(path, weights_only=False)["optimizer"]["param_groups"][0]["fused"] is False


def test_the_lr_schedule_follows_the_step_across_a_resume(tmp_path):
    def logged_lrs(name):
        lines = [json.loads(line) for line in open(tmp_path / name / "metrics.jsonl")]
        return [line["lr"] for line in lines if line["kind"] == "train"]

    schedule = dict(lr=1e-3, lr_milestones=(2, 3), lr_decay=0.5)
    train(small_config(tmp_path, "decay", steps=4, **schedule))
    assert logged_lrs("decay") == pytest.approx([1e-3, 1e-3, 5e-4, 2.5e-4])
    # the optimizer state saved at step 2 holds lr 1e-3; the resumed run must use the new --lr
    train(small_config(tmp_path, "changed", steps=2))
    train(small_config(tmp_path, "changed", steps=4, resume="auto", lr=1e-4))
    assert logged_lrs("changed") == pytest.approx([1e-3, 1e-3, 1e-4, 1e-4])
    cosine = dict(lr=1e-3, lr_schedule="cosine", lr_min=1e-4)
    train(small_config(tmp_path, "cosine", steps=2, **cosine))
    train(small_config(tmp_path, "cosine", steps=4, resume="auto", **cosine))  # --steps sets the cosine's length
    assert logged_lrs("cosine")[2:] == pytest.approx([1e-4 + 9e-4 * (1 + math.cos(math.pi * s / 4)) / 2
                                                      for s in (2, 3)])
    assert training.learning_rate(TrainConfig(steps=4, **cosine), 4) == pytest.approx(1e-4)
    train(small_config(tmp_path, "warmup", steps=2, lr=1e-3, lr_warmup=3))  # a fresh Adam's first steps ramp up
    train(small_config(tmp_path, "warmup", steps=4, resume="auto", lr=1e-3, lr_warmup=3))
    assert logged_lrs("warmup") == pytest.approx([1e-3 / 3, 2e-3 / 3, 1e-3, 1e-3])
    assert training.learning_rate(TrainConfig(steps=4, lr_warmup=2, **cosine), 0) == pytest.approx(5e-4)
    assert TrainConfig(lr=1e-6).lr_min == 1e-5  # the step schedule takes any lr
    for bad in (dict(lr_milestones=(3, 2)), dict(lr_milestones=(0,)), dict(lr_decay=0.0),
                dict(lr_schedule="cosine", lr_milestones=(2,)), dict(lr_schedule="cosine", lr_min=1.0),
                dict(lr_warmup=-1)):
        with pytest.raises(ValueError, match="lr_milestones|lr_decay|lr_min|lr_warmup"):
            TrainConfig(**bad)
    parser = argparse.ArgumentParser()  # the command line takes any number of milestones
    cli._train_parser(parser.add_subparsers())
    assert parser.parse_args(["train", "--lr-milestones", "10", "20"]).lr_milestones == [10, 20]


def test_a_non_finite_loss_stops_before_any_checkpoint(tmp_path, monkeypatch):
    def nan_loss(pred, *args):
        time.sleep(0.2)  # outlasts the time limit below, so the next check stops the run
        return pred.sum() * float("nan")

    monkeypatch.setattr(training, "msdc_smooth_l1", nan_loss)
    # at a checkpoint step, and at the checkpoint of a time-limit stop between log steps
    for name, overrides in (("at_step", dict(checkpoint_every=1)),
                            ("time_limit", dict(log_every=100, checkpoint_every=100, eval_every=100, time_limit=0.1))):
        with pytest.raises(FloatingPointError, match="loss is nan by step 1"):
            train(small_config(tmp_path, name, steps=100, **overrides))
        assert not os.path.exists(tmp_path / name / "checkpoint.pt")


def test_the_train_command_reports_a_non_finite_loss_in_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(training, "msdc_smooth_l1", lambda pred, *args: pred.sum() * float("nan"))
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["train", "--model", "small", "--max-disp", "32", "--crop", "64", "96", "--batch-size", "1",
                  "--workers", "0", "--val-size", "0", "--steps", "3", "--log-every", "1", "--no-progress",
                  "--no-tensorboard", "--out-dir", str(tmp_path / "run")])
    assert exit_info.value.code == 1
    assert capsys.readouterr().err.strip().splitlines()[-1] == \
        "python -m msdc_ext train: loss is nan by step 1; stopping (last checkpoint kept)"


def test_sampler_resumes_and_shards():
    stream = ShardedShuffle(10, seed=3)
    first = [i for _, i in zip(range(25), stream)]
    assert sorted(first[:10]) == list(range(10)) and first[:10] != first[10:20]  # new order each epoch
    assert [i for _, i in zip(range(12), ShardedShuffle(10, seed=3, start=13))] == first[13:25]
    ranks = [[i for _, i in zip(range(5), ShardedShuffle(10, 3, rank, 2))] for rank in range(2)]
    assert sorted(ranks[0] + ranks[1]) == list(range(10))
    with pytest.raises(ValueError, match="too small"):
        ShardedShuffle(1, 0, 0, 2)


def test_config_files_and_bad_values(tmp_path):
    yaml_path = tmp_path / "run.yaml"
    yaml_path.write_text("model: small\nmax_disp: 32\ncrop: [64, 96]\nbatch_size: 3\n")
    config = TrainConfig.from_file(str(yaml_path), batch_size=5)
    assert config.crop == (64, 96) and config.batch_size == 5  # the command line wins
    json_path = tmp_path / "run.json"
    json_path.write_text(json.dumps({"model": "small", "lr": 2e-4}))
    assert TrainConfig.from_file(str(json_path)).lr == 2e-4
    json_path.write_text(json.dumps({"modle": "small"}))
    with pytest.raises(ValueError, match="unknown TrainConfig fields"):
        TrainConfig.from_file(str(json_path))
    kitti = tmp_path / "kitti.yaml"  # a file's data_root stays, unused, when the command line picks the synthetic pairs
    kitti.write_text("dataset: kitti2015\ndata_root: /data/kitti\n")
    parser = cli.build_parser()
    assert cli._train_config(parser.parse_args(["train", "--config", str(kitti), "--dataset", "synthetic"])).dataset \
        == "synthetic"
    with pytest.raises(ValueError, match="--data-root: the synthetic pairs are rendered, not read"):
        cli._train_config(parser.parse_args(["train", "--data-root", "/data"]))
    binary = tmp_path / "weights.json"
    binary.write_bytes(b"\xe9\x00\xff" * 10)
    with pytest.raises(ValueError, match=f"config file '{binary}' is not text; expected YAML or JSON"):
        TrainConfig.from_file(str(binary))
    for bad, message in [(dict(amp="fp8"), "amp"), (dict(crop=(60, 96)), "crop"), (dict(model="big"), "model"),
                         (dict(dataset="kitti2015"), "data_root"), (dict(batch_size=0), "batch_size"),
                         (dict(occluded="all"), "occluded must be one of occ, noc"),
                         (dict(dataset="sceneflow", data_root="/data", occluded="noc"),
                          "occluded: dataset 'sceneflow' has no ground truth of visible pixels alone"),
                         (dict(time_limit=-5.0), "time_limit and grad_clip must be >= 0"),
                         (dict(grad_clip=-1.0), "time_limit and grad_clip must be >= 0"),
                         (dict(seed=-1), r"seed must be in \[0, 2\*\*32 - 2\*\*16\], got -1"),
                         (dict(seed=2**32), r"seed must be in \[0, 2\*\*32 - 2\*\*16\]"),
                         (dict(crop=(32, 32), batch_size=1, max_disp=32),
                          r"batch_size 1 with crop \(32, 32\) and max_disp 32 leaves one value of each channel")]:
        with pytest.raises(ValueError, match=message):
            TrainConfig(**bad)
    # two values of each channel at the coarsest level are enough to train
    assert train(small_config(tmp_path, "coarsest", steps=1, crop=(32, 32), val_size=0))["step"] == 1


def test_the_loss_sees_occluded_pixels_unless_told_noc(tmp_path, capsys):
    # occluded and out-of-frame pixels are labelled, as in Scene Flow; noc keeps only the visible ones
    labels = {}
    for occluded in ("occ", "noc"):
        train_set, val_set = training.training_datasets(small_config(tmp_path, occluded=occluded))
        labels[occluded] = [item[3].bool() for item in (train_set[0], val_set[0])]
        if occluded == "occ":  # every pixel in range, of the training crop and of the held-out pair
            assert all(torch.equal(mask, (item[2] > 0) & (item[2] < 32))
                       for mask, item in zip(labels["occ"], (train_set[0], val_set[0])))
    for every, visible in zip(labels["occ"], labels["noc"]):
        assert (every & ~visible).any() and not (visible & ~every).any()
    assert TrainConfig().occluded == "occ"
    # a resume may change the labels, like the lr, and says so
    train(small_config(tmp_path, steps=1, occluded="noc", resume="auto"))
    train(small_config(tmp_path, steps=2, resume="auto"))
    assert "trained with --occluded noc; it goes on with --occluded occ" in capsys.readouterr().out
    # a synthetic run saved before the option trained on visible pixels; KITTI always read disp_occ
    path = tmp_path / "run" / "checkpoint.pt"
    state = torch.load(path, weights_only=False)
    del state["config"]["occluded"]
    torch.save(state, path)
    train(small_config(tmp_path, steps=3, resume="auto"))
    assert "trained with --occluded noc; it goes on with --occluded occ" in capsys.readouterr().out
    assert as_saved_now({"dataset": "kitti2015"})["occluded"] == "occ" and as_saved_now({})["occluded"] == "noc"


def test_synthetic_generator_options(tmp_path, capsys):
    # --synthetic sets the generator's fields; the size and range stay those of --crop and --max-disp
    config = small_config(tmp_path, synthetic={"thin_prob": 0, "objects": [1, 2], "photometric": False})
    assert config.synthetic_config() == SyntheticConfig(height=64, width=96, max_disp=32, thin_prob=0, objects=(1, 2),
                                                        photometric=False)
    assert training.training_datasets(config)[0].config == config.synthetic_config()
    for bad, message in [({"thin_prob": "none"}, "synthetic: thin_prob must be a finite number, got 'none'"),
                         ({"width": 128}, "synthetic: width is set by --crop and --max-disp"),
                         ({"thin": 0.1}, "synthetic: unknown generator option 'thin'; the options are curved_prob,"),
                         ({"natural_texture_prob": 0.9, "flat_texture_prob": 0.2},
                          "synthetic: the *_prob fields must lie in [0, 1], and the texture ones must sum to at most"),
                         ({"objects": [3]}, "synthetic: objects must be a list of 2 integers"),
                         ({"objects": [0, 100]}, "synthetic: objects must be a (min, max) range with 0 <= min <= max "
                                                 "<= 64"),
                         ({"near_bias": float("nan")}, "synthetic: near_bias must be a finite number, got nan")]:
        with pytest.raises(ValueError, match=re.escape(message)):
            small_config(tmp_path, synthetic=bad)
    assert small_config(tmp_path, synthetic={"objects": (1, 2)}).synthetic == {"objects": [1, 2]}  # as JSON keeps it
    with pytest.raises(ValueError, match="the generator's options need dataset 'synthetic', got 'kitti2015'"):
        small_config(tmp_path, dataset="kitti2015", data_root=str(tmp_path), synthetic={"thin_prob": 0})
    # on the command line: KEY=VALUE with JSON values, kept in config.json; a resume must keep them
    out = str(tmp_path / "cli")
    flags = ["train", "--model", "small", "--max-disp", "32", "--crop", "64", "96", "--batch-size", "1", "--steps", "1",
             "--workers", "0", "--val-size", "0", "--no-progress", "--no-tensorboard", "--out-dir", out]
    cli.main([*flags, "--synthetic", "thin_prob=0", "photometric=false", "--synthetic", "objects=[1,2]"])
    with open(os.path.join(out, "config.json")) as f:
        assert json.load(f)["synthetic"] == {"thin_prob": 0, "photometric": False, "objects": [1, 2]}
    capsys.readouterr()
    for flag, message in [("near_bias=NaN", "synthetic: near_bias must be a finite number, got nan"),
                          ("thin_prob=.5x", "synthetic: thin_prob must be a finite number, got '.5x'")]:
        with pytest.raises(SystemExit) as error:
            cli.main([*flags, "--out-dir", str(tmp_path / "refused"), "--synthetic", flag])
        assert error.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "refused").exists()
    # a checkpoint older than --synthetic rendered the defaults: a resume with other options is refused
    old = tmp_path / "old"
    cli.main([*flags, "--out-dir", str(old)])
    state = torch.load(old / "checkpoint.pt", weights_only=False)
    del state["config"]["synthetic"]
    torch.save(state, old / "checkpoint.pt")
    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main([*flags, "--out-dir", str(old), "--steps", "2", "--resume", "auto", "--synthetic", "thin_prob=.5"])
    assert "another data stream (synthetic {} -> {'thin_prob': 0.5})" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        cli.main([*flags, "--steps", "2", "--resume", "auto", "--synthetic", "thin_prob=0.5"])
    assert error.value.code == 2 and "was trained on another data stream (synthetic {'thin_prob': 0, " in \
        capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        cli.main([*flags, "--synthetic", "thin_prob"])
    assert error.value.code == 2 and "--synthetic: expected KEY=VALUE, got 'thin_prob'" in capsys.readouterr().err
    # a config file's generator options and the flag's add up, the flag winning
    path = tmp_path / "run.json"
    path.write_text(json.dumps({"model": "small", "synthetic": {"thin_prob": 0.5, "curved_prob": 0}}))
    assert TrainConfig.from_file(str(path), synthetic={"thin_prob": 0}).synthetic == {"thin_prob": 0, "curved_prob": 0}


def test_a_run_started_from_weights_keeps_their_seeds_for_eval(tmp_path, capsys):
    train(small_config(tmp_path, "first", steps=2, seed=5))
    export_weights(str(tmp_path / "first/checkpoint.pt"), str(tmp_path / "first.pt"))
    tuned = small_config(tmp_path, "tuned", steps=2, seed=7, init=str(tmp_path / "first.pt"))
    train(tuned)
    assert synthetic_seeds(read_checkpoint(str(tmp_path / "tuned/checkpoint.pt"))) == [5, 7]
    train(dataclasses.replace(tuned, steps=3, resume="auto"))  # a resume neither loses nor repeats them
    export_weights(str(tmp_path / "tuned/checkpoint.pt"), str(tmp_path / "tuned.pt"))
    model, config, seeds = load_network(str(tmp_path / "tuned.pt"))
    assert config["seed"] == 7 and not model.training
    assert seeds == [5, 7] and held_out_seed(seeds) == 5  # the first run's held-out pairs, new to both runs
    for seed in (4, 6):  # seed 5's and seed 7's training pairs are their held-out pairs
        with pytest.raises(ValueError, match=f"^--seed {seed}: its held-out pairs are the training pairs of seed "):
            held_out_seed(seeds, seed)
    # validation pairs of seed 6 are seed 7's training pairs: refused before anything is written
    with pytest.raises(ValueError, match="^seed 6: its held-out pairs are the training pairs of seed 7, "):
        train(small_config(tmp_path, "overlap", steps=2, seed=6, val_size=1, init=str(tmp_path / "tuned.pt")))
    assert not (tmp_path / "overlap").exists()
    # training on seed 8 takes the held-out pairs of seed 7 away from eval, which says where it goes instead
    capsys.readouterr()
    train(small_config(tmp_path, "next", steps=1, seed=8, val_size=0, init=str(tmp_path / "tuned.pt")))
    assert "seed 8's training pairs are the held-out pairs of seed 7, which " in capsys.readouterr().out
    assert held_out_seed(synthetic_seeds(read_checkpoint(str(tmp_path / "next/checkpoint.pt")))) == 5
    # a run on another dataset keeps the seeds of the synthetic pairs its initial weights trained on
    assert synthetic_seeds({"config": {"dataset": "kitti2015", "seed": 3}, "synthetic_seeds": [5, 7]}) == [5, 7]


def test_command_line_train_then_eval_and_predict(tmp_path, capsys):
    out = tmp_path / "cli"
    cli.main(["train", "--model", "small", "--max-disp", "32", "--crop", "64", "96", "--batch-size", "2",
              "--steps", "2", "--val-size", "1", "--workers", "1", "--amp", "none", "--no-progress",
              "--no-tensorboard", "--out-dir", str(out)])
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["final"]["loss"] > 0
    checkpoint = str(out / "checkpoint.pt")
    cli.main(["eval", "--checkpoint", checkpoint, "--limit", "2", "--height", "64", "--width", "96"])
    printed = capsys.readouterr().out
    assert ">3px" in printed and json.loads(printed.strip().splitlines()[-1])["pixels"] > 0

    left = (np.random.default_rng(0).random((45, 70, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "left.png"), left)
    cv2.imwrite(str(tmp_path / "right.png"), np.roll(left, -3, axis=1))
    cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--out", str(tmp_path / "pred"),
              "--checkpoint", checkpoint])
    kitti = cv2.imread(str(tmp_path / "pred/disparity_kitti.png"), cv2.IMREAD_UNCHANGED)
    assert kitti.dtype == np.uint16 and kitti.shape == (45, 70)
    assert cv2.imread(str(tmp_path / "pred/disparity.png")).shape == (45, 70, 3)
    from msdc_ext.data.io import read_pfm

    assert read_pfm(str(tmp_path / "pred/disparity.pfm")).shape == (45, 70)
    # a search range other than the trained one: the same weights over 0-64 px, the config as trained
    state = read_checkpoint(checkpoint)
    model, config = load_checkpoint(checkpoint, state=state, search_range=64)
    assert model.max_disp == 64 and config["max_disp"] == state["config"]["max_disp"] == 32
    capsys.readouterr()
    cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--out", str(tmp_path / "wide"),
              "--checkpoint", checkpoint, "--search-range", "64"])
    assert " on cpu, searching 0-64 px: " in capsys.readouterr().out
    wide = read_pfm(str(tmp_path / "wide/disparity.pfm"))
    expected = predict_disparity(model, *(io.image_tensor(io.read_image(str(tmp_path / name)))[None]
                                          for name in ("left.png", "right.png")))[0].numpy()
    np.testing.assert_array_equal(wide, expected)
    assert not np.array_equal(wide, read_pfm(str(tmp_path / "pred/disparity.pfm")))
    cli.main(["eval", "--checkpoint", checkpoint, "--limit", "1", "--height", "64", "--width", "96",
              "--max-disp", "64", "--search-range", "64"])
    printed = capsys.readouterr().out
    metrics = json.loads(printed.strip().splitlines()[-1])
    assert "pixels, searching 0-64 px: EPE" in printed and (metrics["search_range"], metrics["max_disp"]) == (64, 64)
    for search in ("40", "0", "-32"):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(["predict", str(tmp_path / "left.png"), str(tmp_path / "right.png"), "--out",
                      str(tmp_path / "bad"), "--checkpoint", checkpoint, f"--search-range={search}"])
        assert exit_info.value.code == 2 and re.search(
            f"predict: --search-range must be a positive multiple of 32 .*, got {search}$", capsys.readouterr().err)
    for argv, message in ((["eval", "--checkpoint", str(tmp_path / "none.pt")], "eval: checkpoint .* does not exist"),
                          (["train", "--amp", "fp8"], "train: amp must be one of auto, bf16, fp16, none")):
        with pytest.raises(SystemExit) as exit_info:
            cli.main(argv)
        assert exit_info.value.code == 2 and re.search(message, capsys.readouterr().err)


def test_torchrun_two_gloo_processes(tmp_path):
    out = tmp_path / "ddp"
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", "--master_port=29517",
               "-m", "msdc_ext", "train", "--model", "small", "--max-disp", "32", "--crop", "64", "96",
               "--batch-size", "1", "--steps", "3", "--val-size", "1", "--eval-every", "3", "--log-every", "1",
               "--workers", "0", "--amp", "none", "--no-progress", "--no-tensorboard", "--device", "cpu",
               "--out-dir", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=300, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    state = torch.load(out / "checkpoint.pt", weights_only=False)
    assert state["step"] == 3
    lines = [json.loads(line) for line in open(out / "metrics.jsonl")]
    assert [line["step"] for line in lines if line["kind"] == "train"] == [1, 2, 3]  # rank 0 logs alone
    assert [line["step"] for line in lines if line["kind"] == "val"] == [3]


@pytest.mark.parametrize("weights, model, motorcycle_epe", [(None, "paper", 1.039), ("compact", "compact", 2.016)],
                         ids=["default", "compact"])
def test_demo_runs_the_bundled_weights(tmp_path, capsys, monkeypatch, weights, model, motorcycle_epe):
    threads = []  # demo takes every core unless OMP_NUM_THREADS chooses
    monkeypatch.setattr(torch, "set_num_threads", threads.append)
    if weights is None:
        monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    else:
        monkeypatch.setenv("OMP_NUM_THREADS", str(torch.get_num_threads()))
    cli.main(["demo", "--out", str(tmp_path), "--device", "cpu", *([] if weights is None else ["--weights", weights])])
    assert threads == ([max(1, os.cpu_count() or 1)] if weights is None else [])
    printed = capsys.readouterr().out
    assert printed.startswith(f"MSDC-Net (model {model!r}, max_disp 192) on Middlebury Motorcycle")
    epe = float(printed.split("EPE ")[1].split(" px")[0])
    assert epe == pytest.approx(motorcycle_epe, abs=0.01)  # WEIGHTS.md's CPU fp32 figures: the right file, loaded right
    for name in ("disparity.png", "error.png", "disparity_kitti.png", "disparity.pfm"):
        assert (tmp_path / name).stat().st_size > 0


def test_bench_command_on_the_small_model(capsys):
    cli.main(["bench", "--small", "--batch", "1", "--height", "64", "--width", "96", "--max-disp", "32",
              "--steps", "1", "--warmup", "1", "--device", "cpu"])
    rows = [json.loads(line) for line in capsys.readouterr().out.strip().splitlines()]
    assert [(r["ops"], r["amp"]) for r in rows] == [("reference", "none"), ("ext", "none"), ("ext", "bf16")]
    assert all(r["samples_per_s"] > 0 for r in rows)


def test_eval_on_kitti2015_reports_d1_with_the_object_maps(tmp_path, capsys):
    from msdc_ext.data.io import write_kitti_disparity
    from msdc_ext.models import msdcnet_small

    rng = np.random.default_rng(1)
    for folder in ("image_2", "image_3", "disp_occ_0", "obj_map"):
        os.makedirs(tmp_path / "kitti" / "training" / folder)
    for i in range(5):  # the fifth frame is the val split
        name = f"{i:06d}_10.png"
        image = (rng.random((40, 70, 3)) * 255).astype(np.uint8)
        cv2.imwrite(str(tmp_path / "kitti/training/image_2" / name), image)
        cv2.imwrite(str(tmp_path / "kitti/training/image_3" / name), np.roll(image, -4, axis=1))
        disparity = np.full((40, 70), 4.0, np.float32)
        write_kitti_disparity(str(tmp_path / "kitti/training/disp_occ_0" / name), disparity)
        objects = np.zeros((40, 70), np.uint8)
        objects[10:30, 20:50] = 1
        cv2.imwrite(str(tmp_path / "kitti/training/obj_map" / name), objects)
    checkpoint = tmp_path / "small.pt"
    torch.save({"model": msdcnet_small().state_dict(), "config": {"model": "small", "max_disp": 32,
                                                                   "recovery": "trilinear"}}, checkpoint)
    with pytest.raises(SystemExit):  # KITTI has no seed to choose
        cli.main(["eval", "--checkpoint", str(checkpoint), "--dataset", "kitti2015", "--root", str(tmp_path), "--seed",
                  "1"])
    assert capsys.readouterr().err.strip() == ("python -m msdc_ext eval: --seed: only the synthetic pairs have a "
                                               "seed, not dataset 'kitti2015'")
    cli.main(["eval", "--checkpoint", str(checkpoint), "--dataset", "kitti2015", "--root", str(tmp_path / "kitti")])
    metrics = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert all(np.isfinite(metrics[k]) for k in ("d1_bg", "d1_fg", "d1_all", "epe"))
    kitti = ["eval", "--checkpoint", str(checkpoint), "--dataset", "kitti2015", "--root", str(tmp_path / "kitti")]
    for split, message in (("test", "--split 'test': kitti2015 is scored on val, train, all (it has no ground "
                                    "truth)"),
                           ("nope", "--split 'nope': kitti2015 is scored on val, train, all")):
        with pytest.raises(SystemExit):
            cli.main([*kitti, "--split", split])
        assert capsys.readouterr().err.strip() == f"python -m msdc_ext eval: {message}"
    with pytest.raises(SystemExit):
        cli.main(["eval", "--checkpoint", str(checkpoint), "--dataset", "middlebury", "--root", str(tmp_path),
                  "--split", "val"])
    assert capsys.readouterr().err.strip() == ("python -m msdc_ext eval: --split 'val': middlebury is scored on "
                                               "every scene, with no --split")
    assert [scored_split(name, None) for name in DATASETS] == ["val", "test", "val", "val", None]
    # a ground truth of another size than its images names the frame's files
    disparity = tmp_path / "kitti/training/disp_occ_0/000004_10.png"
    write_kitti_disparity(str(disparity), np.full((30, 70), 4.0, np.float32))
    with pytest.raises(SystemExit):
        cli.main([*kitti, "--no-progress"])
    err = capsys.readouterr().err.strip()
    assert err.startswith("python -m msdc_ext eval: ") and str(disparity) in err
    assert err.endswith("the views and the disparity must share one size, got 70x40, 70x40, 70x30 (WxH)")


def test_the_batched_stream_gives_the_training_loaders_pairs(tmp_path, monkeypatch):
    """device_batches (the GPU stream, here on the CPU) renders and augments a batch at a time: the same pairs,
    flips, crops, jitter, patches and shifts as the DataLoader's, from any step; only the sensor noise differs."""
    from msdc_ext.data import synthetic

    original = synthetic._draw_camera
    monkeypatch.setattr(synthetic, "_draw_camera", lambda g: (*original(g)[:3], 0.0, 0.0))  # same draws, no noise
    config = small_config(tmp_path, flip_prob=0.5, batch_size=4)
    assert config.photometric and config.eraser_prob > 0 and config.vertical_shift > 0
    train_set, _ = training_datasets(config)
    loader = iter(training_loader(train_set, config, step=3))
    stream = training.device_batches(train_set, config, 3, torch.device("cpu"))
    for _ in range(4):
        ours, theirs = next(stream), next(loader)
        for got, want in zip(ours, theirs):
            assert got.shape == want.shape and got.dtype == want.dtype
            torch.testing.assert_close(got, want, rtol=0, atol=1e-5)
    items = [(index, 1000 + index) for index in range(8)]
    flips = []
    for _, seed in items:
        torch.manual_seed(seed)
        flips.append(bool(torch.rand(()) < 0.5))
    assert any(flips) and not all(flips)  # both kinds of pair in one batch
    batch = train_set.render_batch(items, "cpu")
    for i, item in enumerate(items):
        for got, want in zip(batch, training._SeededItems(train_set)[item]):
            torch.testing.assert_close(got[i], want, rtol=0, atol=1e-5)


def test_the_batched_stream_renders_ahead_in_one_call_and_yields_each_batch_alike(tmp_path, monkeypatch):
    """device_batches renders several batches' pairs in one call (fewer, larger launches on a GPU) and yields them a
    batch at a time: the same batches as one render a batch, from any step, sensor noise included (it is seeded
    by the pair, not by its place in a render)."""
    config = small_config(tmp_path, flip_prob=0.5, batch_size=2)
    assert config.photometric
    train_set, _ = training_datasets(config)
    calls = []
    render_items = train_set.render_items
    monkeypatch.setattr(train_set, "render_items", lambda items, *args: calls.append(len(items)) or
                        render_items(items, *args))
    one = list(itertools.islice(training.device_batches(train_set, config, 1, torch.device("cpu"), ahead=2), 6))
    assert calls == [2] * 6
    ahead = training.device_batches(train_set, config, 1, torch.device("cpu"), ahead=7)  # 3 batches a call
    ahead = list(itertools.islice(ahead, 6))
    assert calls[6:] == [6, 6]
    for got, want in zip(ahead, one):
        assert len(got) == len(want) == 4
        for a, b in zip(got, want):
            assert a.shape[0] == 2 and a.is_contiguous()
            torch.testing.assert_close(a, b, rtol=0, atol=1e-5)


def test_the_batched_stream_draws_the_same_scenes_in_workers(tmp_path):
    """With workers, the scenes of device_batches are drawn in DataLoader workers: the same batches, in order."""
    config = small_config(tmp_path, flip_prob=0.5, batch_size=3)
    train_set, _ = training_datasets(config)
    alone = training.device_batches(train_set, dataclasses.replace(config, workers=0), 2, torch.device("cpu"))
    drawn = training.device_batches(train_set, dataclasses.replace(config, workers=2), 2, torch.device("cpu"))
    for _ in range(3):
        for got, want in zip(next(drawn), next(alone)):
            assert torch.equal(got, want)


def test_the_batched_stream_leaves_the_global_rng_alone(tmp_path):
    """A resumed run restores the global RNG before its first batch: the stream must take nothing from it."""
    config = small_config(tmp_path, workers=1)
    train_set, _ = training_datasets(config)
    stream = training.device_batches(train_set, config, 0, torch.device("cpu"))
    state = torch.get_rng_state()
    next(stream)
    assert torch.equal(torch.get_rng_state(), state)


def test_the_data_device_follows_the_training_device():
    cpu = torch.device("cpu")
    assert training.data_device(TrainConfig(), cpu) == cpu
    with pytest.raises(ValueError, match="data_device: the pairs can be rendered on the GPU only when training on one"):
        training.data_device(TrainConfig(data_device="cuda"), cpu)
    with pytest.raises(ValueError, match="data_device: only the synthetic pairs are rendered on the GPU"):
        TrainConfig(data_device="cuda", dataset="kitti2015", data_root="/data")
    if torch.cuda.is_available():
        gpu = torch.device("cuda", 0)
        assert training.data_device(TrainConfig(), gpu) == gpu
        assert training.data_device(TrainConfig(data_device="cpu"), gpu) == cpu


@pytest.mark.cuda
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
def test_cuda_trains_the_3d_module_in_channels_last_and_its_files_load_anywhere(tmp_path):
    """On CUDA the 3D module trains in channels_last_3d (unless --no-channels-last), with the fused stem and
    Adam's fused kernel (bench_train.py's config k); its checkpoint, resumed run and fp16 export load into a
    fresh, contiguous network on the CPU."""
    seen = {}
    for name, channels_last in (("last", True), ("contiguous", False)):
        # the pairs from the CPU: the GPU renderer's compile would take minutes
        config = small_config(tmp_path, name, device="cuda", data_device="cpu", amp="bf16", steps=2,
                              channels_last=channels_last, ema_decay=0.5, compile=False)  # compiling: minutes
        train(config)
        state = torch.load(tmp_path / name / "checkpoint.pt", weights_only=False)
        conv = next(k for k, v in state["model"].items() if k.startswith("matching.") and v.dim() == 5)
        seen[name] = state["model"][conv].is_contiguous(memory_format=torch.channels_last_3d)
        assert state["model"][conv].is_contiguous() is not channels_last
        assert state["config"]["fused_stem"] and state["optimizer"]["param_groups"][0]["fused"]
        train(dataclasses.replace(config, steps=4, resume="auto"))
        export_weights(str(tmp_path / name / "checkpoint.pt"), str(tmp_path / f"{name}.pt"))
        model, _ = load_checkpoint(str(tmp_path / f"{name}.pt"))
        assert all(p.is_contiguous() for p in model.parameters())
        left = torch.rand(1, 3, 64, 96)
        assert torch.isfinite(predict_disparity(model, left, left, "none")).all()
    assert seen == {"last": True, "contiguous": False}


def test_init_crosses_between_the_heads_without_weights_but_not_to_the_learned_one(tmp_path):
    train(small_config(tmp_path, "trilinear", steps=1, val_size=0))
    export_weights(str(tmp_path / "trilinear/checkpoint.pt"), str(tmp_path / "trilinear.pt"))
    train(small_config(tmp_path, "cubic", steps=1, val_size=0, seed=2, recovery="cubic",
                       init=str(tmp_path / "trilinear.pt")))
    model, config = load_checkpoint(str(tmp_path / "cubic/checkpoint.pt"))
    assert config["recovery"] == "cubic" and model.recovery == "cubic"
    with pytest.raises(ValueError, match=r"was trained with model 'small', max_disp 32, recovery 'trilinear'; this "
                                         r"run asks for model 'small', max_disp 32, recovery 'deconv'"):
        train(small_config(tmp_path, "deconv", steps=1, val_size=0, seed=2, recovery="deconv",
                           init=str(tmp_path / "trilinear.pt")))
