"""python -m msdc_ext ablation in CI size: the four variants train, evaluate and tabulate; a second
run resumes them; a run cut short keeps its finished rows."""
import json
import math

import pytest

from msdc_ext import ablation, cli, paper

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
    with pytest.raises(KeyboardInterrupt):
        cli.main(["ablation", "--steps", "1", *TINY, "--no-motorcycle", "--out-dir", str(tmp_path)])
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
