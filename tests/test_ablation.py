"""python -m msdc_ext ablation in CI size: the four variants train, evaluate and tabulate; a second
run resumes them; a run cut short keeps its finished rows; the data study's variants each change
the training pairs, and tabulate with the noise of the budget."""
import dataclasses
import json
import math

import pytest
import torch

from msdc_ext import ablation, cli, paper
from msdc_ext.checkpoint import read_checkpoint
from msdc_ext.config import TrainConfig
from msdc_ext.studies import DATA_VARIANTS
from msdc_ext.train import training_datasets

# the CI-sized command (--width compact --steps 20 --limit 4), at a small crop and range
TINY = ["--width", "compact", "--limit", "4", "--crop", "32", "64", "--max-disp", "32", "--batch-size", "2",
        "--eval-size", "64", "128", "--workers", "0", "--no-progress", "--log-every", "10", "--checkpoint-every", "10"]


def table(folder):
    with open(folder / "table.json") as f:
        return json.load(f)


def test_ablation_end_to_end_then_resumed(tmp_path, capsys):
    cli.main(["ablation", "--steps", "20", *TINY, "--out-dir", str(tmp_path)])
    report = table(tmp_path)
    assert [(r["features"], r["matching"]) for r in report["rows"]] == [v[:2] for v in paper.TABLE_1_VARIANTS.values()]
    for row in report["rows"]:
        assert row["steps"] == 20 and row["params"] > 3e5 and row["forward_s"] > 0 and row["train_seconds"] > 0
        assert all(math.isfinite(row["synthetic"][k]) for k in ("epe", "bad_1", "bad_3", "bad_5", "rms"))
        assert math.isfinite(row["motorcycle"]["epe"]) and row["paper"] == paper.TABLE_1[
            (row["features"], row["matching"])]
    printed = capsys.readouterr().out
    assert "| MSDC-Net | ours |" in printed and "| | paper | 11.6 % |" in printed
    assert (tmp_path / "table.md").read_text().strip() == ablation.markdown_table(report)
    # a second run with a larger budget resumes every variant where it stopped
    cli.main(["ablation", "--steps", "21", *TINY, "--no-motorcycle", "--out-dir", str(tmp_path)])
    assert "resumed from" in capsys.readouterr().out
    assert [r["steps"] for r in table(tmp_path)["rows"]] == [21] * 4


def test_a_run_cut_short_keeps_its_finished_rows(tmp_path, monkeypatch):
    trained = []

    def train_twice_then_stop(config):
        if len(trained) == 2:
            raise KeyboardInterrupt
        trained.append(config.out_dir)
        return original(config)

    original = ablation.train
    monkeypatch.setattr(ablation, "train", train_twice_then_stop)
    with pytest.raises(SystemExit) as exit_info:
        cli.main(["ablation", "--steps", "1", *TINY, "--no-motorcycle", "--out-dir", str(tmp_path)])
    assert exit_info.value.code == 130
    rows = table(tmp_path)["rows"]
    assert len(rows) == 2 and rows[1]["motorcycle"] is None
    with pytest.raises(SystemExit):  # exactly one budget
        cli.main(["ablation", *TINY, "--out-dir", str(tmp_path)])


def test_runs_of_disjoint_variants_fill_one_table(tmp_path, monkeypatch, capsys):
    out = ["--steps", "1", *TINY, "--no-motorcycle", "--out-dir", str(tmp_path)]
    cli.main(["ablation", *out, "--variants", "multiscale2d_multiscale3d"])
    cli.main(["ablation", *out, "--variants", "single2d_single3d"])
    assert [r["variant"] for r in table(tmp_path)["rows"]] == ["Single scale 2D and 3D conv", "MSDC-Net"]
    # a finished variant keeps its checkpoint and its row: run again, it is neither trained nor evaluated again
    checkpoint = tmp_path / "multiscale2d_multiscale3d" / "checkpoint.pt"
    trained = checkpoint.read_bytes()

    def no_evaluation(*args, **kwargs):
        raise AssertionError("a finished row was evaluated again")

    monkeypatch.setattr(ablation, "evaluate", no_evaluation)
    cli.main(["ablation", *out, "--variants", "multiscale2d_multiscale3d"])
    assert checkpoint.read_bytes() == trained and len(table(tmp_path)["rows"]) == 2
    # rows evaluated another way are not mixed into the table
    monkeypatch.undo()
    cli.main(["ablation", *out, "--variants", "multiscale2d_multiscale3d", "--limit", "2"])
    rows = table(tmp_path)["rows"]
    assert [r["variant"] for r in rows] == ["MSDC-Net"] and rows[0]["setup"]["eval"]["pairs"] == 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        cli.main(["ablation", *out, "--variants", "msdcnet"])
    assert error.value.code == 2 and "--variants: invalid choice: 'msdcnet'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="variants of the architecture study must be a list of some of"):
        ablation.run_ablation(steps=1, variants="single2d_single3d")
    for budget in ({"steps": 0}, {"steps": True}, {"time_limit": 0}, {"time_limit": -5.0}):
        with pytest.raises(ValueError, match="must be a positive number"):
            ablation.run_ablation(**budget)


def test_a_checkpoint_trained_otherwise_or_a_folder_in_use_is_refused(tmp_path, capsys):
    out = [*TINY, "--no-motorcycle", "--out-dir", str(tmp_path), "--variants", "multiscale2d_multiscale3d"]
    cli.main(["ablation", "--time-limit", "0.01", *out])
    capsys.readouterr()
    for budget in (["--time-limit", "0.01"], ["--steps", "1"]):  # a spent time budget trains nothing: still checked
        with pytest.raises(SystemExit) as error:
            cli.main(["ablation", *budget, *out, "--batch-size", "1"])
        message = capsys.readouterr().err
        assert error.value.code == 2 and "was trained with other options (batch_size 2 -> 1)" in message
    # a variant trained past this run's budget would be tabled as if trained within it
    with pytest.raises(SystemExit) as error:
        cli.main(["ablation", "--time-limit", "0.005", *out])
    assert error.value.code == 2 and "under --time-limit 0.01, past this --time-limit 0.005" in capsys.readouterr().err
    # a run stopped early under a larger limit is still within a smaller one: it goes on
    budget = tmp_path / "multiscale2d_multiscale3d" / "budget.json"
    budget.write_text(json.dumps({"seconds": 0.001, "time_limit": 3600}))
    cli.main(["ablation", "--time-limit", "0.005", *out])
    assert json.loads(budget.read_text())["time_limit"] == 0.005
    steps_out = [*TINY, "--no-motorcycle", "--out-dir", str(tmp_path / "steps"), "--variants", "single2d_single3d"]
    cli.main(["ablation", "--steps", "2", *steps_out])
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        cli.main(["ablation", "--steps", "1", *steps_out])
    assert error.value.code == 2 and "variant single2d_single3d is at step 2 in" in capsys.readouterr().err
    assert table(tmp_path / "steps")["budget"]["steps"] == 2
    # how fast the same arithmetic runs is not how a checkpoint trained: older runs resume under newer defaults
    config = dataclasses.asdict(TrainConfig())
    ablation._check_trained_as("x.pt", {**config, "compile": False, "fused_stem": False, "channels_last": False},
                               config)
    with pytest.raises(ValueError, match=r"other options \(lr 0.01 -> 0.001\)"):
        ablation._check_trained_as("x.pt", {**config, "lr": 0.01}, config)
    with ablation._locked(str(tmp_path / "multiscale2d_multiscale3d" / "lock"), wait=False):
        with pytest.raises(SystemExit) as error:
            cli.main(["ablation", "--steps", "1", *out])
    assert error.value.code == 2 and "is in use by another process" in capsys.readouterr().err


def test_the_ranking_sentence_says_whether_it_agrees_with_the_paper():
    def row(variant, epe, mae):
        return {"variant": variant, "synthetic": {"epe": epe}, "paper": {"mae": mae}}

    assert ablation.ranking([row("A", 3.0, 7.34), row("B", 1.0, 1.6)]) == (
        "Ranked by EPE, best first: B < A: the same order as the paper's MAE.")
    assert ablation.ranking([row("A", 1.0, 7.34), row("B", 2.0, 3.6), row("C", 3.0, 1.6)]) == (
        "Ranked by EPE, best first: A < B < C: not the paper's order, which is C < B < A.")


def test_every_data_variant_changes_the_training_pairs():
    base = TrainConfig(model="small", max_disp=32, crop=(64, 128), device="cpu", synthetic={"curved_prob": 0.5})

    def first_pairs(config):
        train_set, _ = training_datasets(config)
        pairs = []
        for index in range(4):
            torch.manual_seed(index)  # as the training loop seeds each item's augmentation
            pairs.append(torch.cat([tensor.flatten().float() for tensor in train_set[index]]))
        return pairs

    reference = first_pairs(base)
    assert all(torch.equal(a, b) for a, b in zip(reference, first_pairs(base)))
    for name, (label, changes_of) in DATA_VARIANTS.items():
        changes = changes_of(base)
        assert bool(changes) == (name != "all") and label
        if "synthetic" in changes:  # the recipe's own generator options are kept
            assert changes["synthetic"]["curved_prob"] == 0.5
        if changes:
            changed = first_pairs(dataclasses.replace(base, **changes))
            assert any(not torch.equal(a, b) for a, b in zip(reference, changed)), name


def test_the_data_study_leaves_one_change_out_per_row(tmp_path, capsys):
    variants = ["all", "no_thin", "no_eraser", "all_other_seed"]
    cli.main(["ablation", "--study", "data", "--steps", "2", *TINY, "--out-dir", str(tmp_path),
              "--variants", *variants])
    report = table(tmp_path)
    assert report["study"] == "data" and report["eval"]["seed"] == 0
    assert [row["name"] for row in report["rows"]] == variants
    assert [row["changes"] for row in report["rows"]] == [{}, {"synthetic": {"thin_prob": 0.0}}, {"eraser_prob": 0.0},
                                                        {"seed": 2}]
    for row in report["rows"]:
        trained = read_checkpoint(str(tmp_path / row["name"] / "checkpoint.pt"))
        assert trained["step"] == 2 and all(trained["config"][key] == value for key, value in row["changes"].items())
        assert math.isfinite(row["synthetic"]["epe"]) and math.isfinite(row["motorcycle"]["epe"])
    printed = capsys.readouterr().out
    assert "| without thin bars and lattices |" in printed and "each row trains 2 steps from scratch" in printed
    first, second = report["rows"][0], report["rows"][3]
    noise = abs(first["synthetic"]["epe"] - second["synthetic"]["epe"])
    assert f"The full recipe's two seeds differ in EPE by {noise:.3f} px on the held-out pairs" in printed
    assert (tmp_path / "table.md").read_text().strip() == ablation.markdown_table(report)
    # one study per folder; a variant of the other study is refused by name
    capsys.readouterr()
    with pytest.raises(SystemExit) as error:
        cli.main(["ablation", "--steps", "1", *TINY, "--out-dir", str(tmp_path)])
    assert error.value.code == 2 and f"{tmp_path} holds variants of the data study (all, no_thin, no_eraser, " \
        "all_other_seed); give the architecture study another --out-dir" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        cli.main(["ablation", "--steps", "1", *TINY, "--out-dir", str(tmp_path / "other"), "--variants", "no_thin"])
    assert "variants of the architecture study must be a list of some of single2d_single3d" in capsys.readouterr().err
    with pytest.raises(ValueError, match="init: the architecture study's variants are different networks"):
        ablation.run_ablation(steps=1, init=str(tmp_path / "all" / "checkpoint.pt"))
    # held-out pairs of seed 1 are the training pairs of seed 2, which the --init network trained on
    with pytest.raises(ValueError, match="--seed 1: its held-out pairs are the training pairs of seed 2, "):
        ablation.run_ablation(steps=1, study="data", seed=1, variants=["all"], out_dir=str(tmp_path / "seed_1"),
                              init=str(tmp_path / "all_other_seed" / "checkpoint.pt"))
    assert not (tmp_path / "seed_1").exists()
    with pytest.raises(ValueError, match="study must be one of architecture, data, got 'augmentation'"):
        ablation.run_ablation(steps=1, study="augmentation")


def test_a_variant_saved_before_the_labels_option_trained_on_visible_pixels():
    config = dataclasses.asdict(TrainConfig(model="small", max_disp=32, crop=(64, 96)))
    saved = {key: value for key, value in config.items() if key != "occluded"}
    with pytest.raises(ValueError, match="other options \\(occluded 'noc' -> 'occ' \\(saved before the option\\)\\)"):
        ablation._check_trained_as("variant.pt", saved, config)
    ablation._check_trained_as("variant.pt", saved, {**config, "occluded": "noc"})  # the same labels: goes on
