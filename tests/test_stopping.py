"""Stopping is saving: real SIGINT and SIGTERM sent to training processes (and their data workers,
as a terminal or a scheduler sends them to the whole process group) end `train`, `train` under
torchrun and `ablation` with a checkpoint, one line and the signal's exit code; the same command
then goes on, bitwise as if never stopped."""
import json
import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from msdc_ext.stopping import StopRequest, stop_requests

TRAIN = ["--model", "small", "--max-disp", "32", "--crop", "64", "96", "--batch-size", "2", "--val-size", "0",
         "--no-progress", "--no-tensorboard", "--device", "cpu", "--log-every", "1", "--checkpoint-every", "1000"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
TIMEOUT = 240


def start(command):
    """A process in a session of its own, so that a signal can go to its whole group."""
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=ENV,
                            start_new_session=True)


def signal_when(process, pattern, signums, count=1):
    """Sends `signums`, 50 ms apart (signals pending together are delivered lowest first), to the
    process group once `pattern` has been printed `count` times; returns (exit code, stdout, stderr)."""
    seen, lines = 0, []
    for line in process.stdout:
        lines.append(line)
        seen += bool(re.search(pattern, line))
        if seen == count:
            for signum in signums:
                os.killpg(process.pid, signum)
                time.sleep(0.05)
            break
    out, err = process.communicate(timeout=TIMEOUT)
    return process.returncode, "".join(lines) + out, err


def run(command):
    done = subprocess.run(command, capture_output=True, text=True, env=ENV, timeout=TIMEOUT)
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


def train_command(out_dir, steps, *extra):
    return [sys.executable, "-m", "msdc_ext", "train", *TRAIN, "--steps", str(steps), "--out-dir", str(out_dir),
            *extra]


def state(folder):
    return torch.load(os.path.join(folder, "checkpoint.pt"), weights_only=False)


def assert_same_training(a, b):
    """Bitwise the same weights and Adam state at the same step."""
    a, b = state(a), state(b)
    assert a["step"] == b["step"]
    assert a["model"].keys() == b["model"].keys()
    assert all(torch.equal(a["model"][key], b["model"][key]) for key in a["model"])
    moments = [(x, y) for i in a["optimizer"]["state"] for x, y in zip(a["optimizer"]["state"][i].values(),
                                                                       b["optimizer"]["state"][i].values())]
    assert moments and all(torch.equal(x, y) for x, y in moments)


def logged_losses(folder):
    return [json.loads(line)["loss"] for line in open(os.path.join(folder, "metrics.jsonl"))]


def stopped_line(out, command="train"):
    lines = [line for line in out.splitlines() if "stopped at step" in line]
    assert len(lines) == 1, out[-2000:]
    match = re.fullmatch(rf"msdc_ext {command}: stopped at step (\d+)(.*)", lines[0])
    assert match, lines[0]
    return int(match.group(1)), match.group(2)


@pytest.mark.parametrize("signums", [(signal.SIGINT,), (signal.SIGTERM, signal.SIGINT)],
                         ids=["sigint", "sigterm-then-sigint"])
def test_a_signal_saves_the_step_and_the_run_resumes_bitwise(tmp_path, signums):
    """With a data worker, which gets the signal too; a second signal right after the first (while
    the step ends and the checkpoint is written) changes nothing."""
    steps = 60
    code, out, err = signal_when(start(train_command(tmp_path / "cut", steps, "--workers", "1")), r"^step 3 ", signums)
    assert code == 128 + signums[0], err[-3000:]
    step, rest = stopped_line(out)
    assert rest == "; resume with --resume auto"
    assert 3 <= step < steps and state(tmp_path / "cut")["step"] == step
    assert "Traceback" not in err and not [f for f in os.listdir(tmp_path / "cut") if ".tmp" in f]
    assert f"resumed from {tmp_path / 'cut'}/checkpoint.pt at step {step}" in run(
        train_command(tmp_path / "cut", steps, "--workers", "1", "--resume", "auto"))
    run(train_command(tmp_path / "straight", steps, "--workers", "1"))
    assert_same_training(tmp_path / "cut", tmp_path / "straight")
    assert logged_losses(tmp_path / "cut") == logged_losses(tmp_path / "straight")


@pytest.mark.parametrize("steps, rest", [(4, "; resume with --resume auto"),
                                         (2, ", the last, during the final validation; the checkpoint is written")],
                         ids=["periodic", "final"])
def test_a_signal_during_a_validation_ends_it_with_the_checkpoint_written(tmp_path, steps, rest):
    command = train_command(tmp_path / "run", steps, "--workers", "0", "--val-size", "2000", "--eval-every", "2")
    code, out, err = signal_when(start(command), r"validating on 2000 pairs at step 2", [signal.SIGTERM])
    assert code == 143, err[-3000:]
    assert stopped_line(out) == (2, rest) and state(tmp_path / "run")["step"] == 2
    assert [line["step"] for line in map(json.loads, open(tmp_path / "run/metrics.jsonl"))
            if line["kind"] == "val"] == []


def test_torchrun_ranks_stop_at_one_step_and_rank_0_saves(tmp_path):
    def torchrun(out_dir, steps, *extra, port):
        return [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2", f"--master_port={port}",
                "-m", "msdc_ext", "train", *TRAIN, "--batch-size", "1", "--workers", "0", "--steps", str(steps),
                "--out-dir", str(out_dir), *extra]

    steps = 60
    # torchrun forwards the signal to both processes, waits for them, then reports the signal itself
    code, out, err = signal_when(start(torchrun(tmp_path / "cut", steps, port=29531)), r"^step 3 ", [signal.SIGTERM])
    step, _ = stopped_line(out)
    assert state(tmp_path / "cut")["step"] == step and re.search(r"got signal: 15", err), err[-3000:]
    assert code != 0 and "Error" not in err.replace("SignalException", "")  # no rank failed on its own
    run(torchrun(tmp_path / "cut", steps, "--resume", "auto", port=29532))
    run(torchrun(tmp_path / "straight", steps, port=29533))
    assert_same_training(tmp_path / "cut", tmp_path / "straight")


def test_ablation_keeps_its_rows_and_the_cut_variant_goes_on(tmp_path):
    tiny = ["--width", "compact", "--limit", "2", "--crop", "32", "64", "--max-disp", "32", "--batch-size", "2",
            "--eval-size", "64", "128", "--workers", "0", "--no-progress", "--log-every", "10",
            "--checkpoint-every", "1000", "--no-motorcycle", "--steps", "60"]

    def ablation(out_dir, *variants):
        return [sys.executable, "-m", "msdc_ext", "ablation", *tiny, "--out-dir", str(out_dir), "--variants", *variants]

    both = ("single2d_single3d", "multiscale2d_multiscale3d")
    # the second "step 10" line is the second variant's
    code, out, err = signal_when(start(ablation(tmp_path / "cut", *both)), r"^step 10 ", [signal.SIGINT], count=2)
    assert code == 130, err[-3000:]
    step, rest = stopped_line(out, "ablation")
    assert rest == f" of variant {both[1]}; its state and the finished rows are in {tmp_path / 'cut'}; run the " \
                   "same command to go on"
    table = json.load(open(tmp_path / "cut/table.json"))
    assert [row["name"] for row in table["rows"]] == [both[0]]
    assert state(tmp_path / "cut" / both[1])["step"] == step < 60
    assert json.load(open(tmp_path / "cut" / both[1] / "budget.json"))["seconds"] > 0
    run(ablation(tmp_path / "cut", *both))
    assert [row["name"] for row in json.load(open(tmp_path / "cut/table.json"))["rows"]] == list(both)
    run(ablation(tmp_path / "straight", both[1]))
    assert_same_training(tmp_path / "cut" / both[1], tmp_path / "straight" / both[1])


def test_stop_requests_record_the_first_signal_and_nest():
    # the handler found at the start (default_int_handler, or SIG_IGN under nohup or in a background job) is the
    # one restored
    found = signal.getsignal(signal.SIGINT)
    with stop_requests() as outer:
        with stop_requests() as inner:
            assert inner is outer
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGINT)
        assert outer.signum == signal.SIGTERM
        assert outer.unless_stopped(lambda: "ran") is None  # stopped already: the work does not start
    assert signal.getsignal(signal.SIGINT) is found
    request = StopRequest()
    assert request.unless_stopped(lambda value: value, 3) == 3


def test_a_stop_signal_ends_interruptible_work_at_once():
    def wait_for_a_signal():
        os.kill(os.getpid(), signal.SIGINT)
        for _ in range(10**8):  # the handler raises inside here
            pass
        return "finished"

    with stop_requests() as request:
        assert request.unless_stopped(wait_for_a_signal) is None
        assert request.signum == signal.SIGINT
