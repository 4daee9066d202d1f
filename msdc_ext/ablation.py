"""Ablation studies, reproducible: `python -m msdc_ext ablation` trains variants of one recipe the
same way (the same synthetic data stream, crops, schedule and budget), evaluates them on the same
held-out synthetic pairs and on the Middlebury Motorcycle pair (read only), and writes the table as
Markdown and JSON. Two studies:
- architecture: the paper's Table 1, the four variants of MSDC-Net's 2D and 3D modules, with the
  paper's figures beside ours;
- data: the training recipe (the generator's realism and the augmentation all on, as by default)
  with one of those changes left out per row (natural-image textures, untextured and repetitive
  surfaces, the view-dependent effects, thin structures, colour jitter, eraser patches, vertical
  misalignment), and the full recipe with another seed, whose distance from the first row is one
  sample of the noise of the budget.

Each variant trains in <out_dir>/<variant>/ with --resume auto and keeps its evaluated row, with
the setup that made it, in <out_dir>/<variant>/row.json. After each variant the table is rewritten
from every row in <out_dir> of the same setup, so a run that is cut short keeps its finished rows,
a second run goes on where the first stopped, and processes given disjoint `variants` fill one
table (for example one process per core, each with OMP_NUM_THREADS=1, so that each variant's times
are those of one core). A variant's folder is locked while it trains, and a checkpoint trained with
other options is refused. The budget is --steps per variant, or --time-limit seconds of training per
variant (the seconds spent are kept in <out_dir>/<variant>/budget.json).
"""
import contextlib
import dataclasses
import fcntl
import json
import os
import statistics
import time

from .benchmark import timed_runs
from .checkpoint import read_checkpoint, synthetic_seeds
from .config import TrainConfig, as_saved_now
from .data.datasets import check_held_out_is_new, make_dataset, motorcycle_pair
from .data.io import writable_folder, write_atomically
from .data.synthetic import SyntheticConfig
from .inference import evaluate, load_checkpoint, predict_disparity
from .metrics import disparity_metrics
from .models import count_parameters
from .paper import TABLE_1
from .runtime import resolve_amp, resolve_device
from .stopping import TrainingStopped, stop_requests
from .studies import STUDIES
from .train import train

__all__ = ["run_ablation", "markdown_table", "ranking"]

# TrainConfig fields that say where a run writes, how it reports, how long it runs and how fast its same
# arithmetic goes (compiled, the fused stem, the 3D module's memory layout), not what it trains: rows (and
# checkpoints) that differ only in these belong to one table
_BOOKKEEPING = {"out_dir", "resume", "extra", "steps", "time_limit", "device", "workers", "log_every", "eval_every",
                "checkpoint_every", "image_every", "tensorboard", "progress", "val_size", "compile", "fused_stem",
                "channels_last"}


def _read_json(path):
    if not os.path.isfile(path):
        return None
    with open(path) as f:
        try:
            return json.load(f)
        except json.JSONDecodeError as error:
            raise ValueError(f"{path} is not a JSON file of python -m msdc_ext ablation ({error})") from None


def _write_text(path, text):
    def write(temporary):
        with open(temporary, "w") as f:
            f.write(text)

    write_atomically(path, write)  # other processes of the same table read these files


def _write_json(path, content):
    _write_text(path, json.dumps(content, indent=1))


@contextlib.contextmanager
def _locked(path, wait):
    """An exclusive lock on the file at `path` for the block; without `wait`, a lock held by another
    process is a ValueError."""
    with open(path, "a") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
        except BlockingIOError:
            raise ValueError(f"{os.path.dirname(path)} is in use by another process ({path} is locked); "
                             "give each process its own --variants") from None
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def _training_options(config):
    """The fields of a config dict that say how it trains, as JSON would store them."""
    return json.loads(json.dumps({k: v for k, v in config.items() if k not in _BOOKKEEPING}))


def _check_trained_as(path, saved_config, config):
    saved, wanted = _training_options(as_saved_now(saved_config)), _training_options(config)
    changed = [f"{key} {saved[key]!r} -> {value!r}" + ("" if key in saved_config else " (saved before the option)")
               for key, value in wanted.items()
               if key in saved and saved[key] != value]  # a field newer than the checkpoint is not a change
    if changed:
        raise ValueError(f"checkpoint {path!r} was trained with other options ({', '.join(changed)}); run with the "
                         "options it was trained with, or give another --out-dir")


def _check_within_budget(name, folder, step, steps, time_limit):
    """A variant trained past this run's budget would enter its table as if trained within it."""
    if steps is not None and step > steps:
        raise ValueError(f"variant {name} is at step {step} in {folder}, past --steps {steps}; give --steps {step} "
                         "or more, or another --out-dir")
    budget = _read_json(os.path.join(folder, "budget.json")) or {}
    spent, trained_within = budget.get("seconds", 0.0), budget.get("time_limit")
    # a run overshoots its limit by its last step and checkpoint: only a larger limit than this one tells
    if time_limit is not None and trained_within is not None and spent > time_limit and trained_within > time_limit:
        raise ValueError(f"variant {name} has trained {spent:.0f} s in {folder}, under --time-limit "
                         f"{trained_within:g}, past this --time-limit {time_limit:g}; give --time-limit "
                         f"{trained_within:g} or more, or another --out-dir")


def _setup(study, base, budget, evaluation, device):
    """What a row of the table depends on: the study, the training options of its recipe (the
    config before a variant's changes), the budget, the evaluation and the kind of device."""
    shared = {k: v for k, v in _training_options(dataclasses.asdict(base)).items()
              if k not in ("features", "matching")}
    return {"study": study, "train": shared, "budget": budget, "eval": evaluation, "device": device.type}


def _spent_seconds(folder):
    budget = _read_json(os.path.join(folder, "budget.json"))
    return budget["seconds"] if budget else 0.0


def _train_variant(config, time_limit):
    """Trains (or resumes) one variant within its budget; returns the seconds trained so far."""
    spent = _spent_seconds(config.out_dir)
    if time_limit:
        remaining = time_limit - spent
        if remaining <= 0:
            return spent
        config = dataclasses.replace(config, time_limit=remaining)
    start = time.perf_counter()
    try:
        train(config)
    finally:  # a run cut short (an exception, Ctrl-C) is charged its seconds, lost steps included
        spent += time.perf_counter() - start
        _write_json(os.path.join(config.out_dir, "budget.json"), {"seconds": spent, "time_limit": time_limit})
    return spent


def _forward_seconds(model, left, right, device, amp, repeats=3):
    """Median seconds of one B=1 prediction at the evaluation size, after one warm-up."""
    def predict():
        predict_disparity(model, left[None].to(device), right[None].to(device), amp)

    return statistics.median(timed_runs(predict, device, repeats, warmup=1))


def run_ablation(width="compact", out_dir="runs/ablation", steps=None, time_limit=None, limit=64,
                 eval_size=(384, 768), device="", amp="auto", progress=True, motorcycle=True, study="architecture",
                 variants=None, **train_options):
    """Trains and evaluates the given variants of `study` (names from STUDIES[study], all of them
    by default, taken in the table's order); returns the table's report, also written to
    <out_dir>/table.json and table.md after each variant, whose rows include those that other runs
    finished in out_dir with the same setup. `train_options` are the TrainConfig fields of the
    recipe that the variants change. `motorcycle=False` leaves out the Motorcycle columns."""
    if study not in STUDIES:
        raise ValueError(f"study must be one of {', '.join(STUDIES)}, got {study!r}")
    names = STUDIES[study]
    variants = tuple(names) if variants is None else variants
    if (steps is None) == (time_limit is None):
        raise ValueError("give exactly one budget per variant: steps or time_limit")
    if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
        raise ValueError(f"steps must be a positive number of training steps per variant, got {steps!r}")
    if time_limit is not None and not time_limit > 0:
        raise ValueError(f"time_limit must be a positive number of seconds per variant, got {time_limit!r}")
    if isinstance(variants, str) or not variants or set(variants) - set(names):
        raise ValueError(f"variants of the {study} study must be a list of some of {', '.join(names)}; "
                         f"got {variants!r}")
    if study == "architecture" and train_options.get("init"):
        raise ValueError("init: the architecture study's variants are different networks, so they train from "
                         "scratch; --init is for the data study")
    for other in set(STUDIES) - {study}:
        found = [name for name in STUDIES[other] if os.path.isdir(os.path.join(out_dir, name))]
        if found:
            raise ValueError(f"{out_dir} holds variants of the {other} study ({', '.join(found)}); give the "
                             f"{study} study another --out-dir")
    device = resolve_device(device)
    amp = resolve_amp(amp, device)
    base = TrainConfig(out_dir=out_dir, model=width, steps=steps if steps is not None else 10**9, resume="auto",
                       device=str(device), amp=amp, progress=progress, **train_options)
    # the held-out pairs (split "val" of the seed, rendered from seed + 1), and each variant's own
    # validation pairs, must be new to the network the variants start from
    initial_seeds = synthetic_seeds(read_checkpoint(base.init)) if base.init else []
    check_held_out_is_new(initial_seeds, base.seed, "--seed",
                          f"give the study another --seed (the network is --init {base.init})")
    if base.val_size:
        for name, (_, changes_of) in names.items():
            if name in variants:
                check_held_out_is_new(initial_seeds, changes_of(base).get("seed", base.seed), "seed",
                                      "give another --seed or val_size 0")
    evaluation = {"pairs": limit, "size": list(eval_size), "range": [0, 192], "seed": base.seed,
                  "occluded": base.occluded, "motorcycle": motorcycle}
    budget = {"steps": steps, "time_limit": time_limit}
    setup = _setup(study, base, budget, evaluation, device)
    held_out = make_dataset("synthetic", split="val", size=limit, seed=base.seed, occluded=base.occluded,
                            synthetic=SyntheticConfig(height=eval_size[0], width=eval_size[1], max_disp=192))
    real_pair = motorcycle_pair() if motorcycle else None
    writable_folder(out_dir, "--out-dir")
    # every variant's config first: one that a change makes invalid fails before any trains
    variant_changes = {name: changes_of(base) for name, (_, changes_of) in names.items() if name in variants}
    configs = {name: dataclasses.replace(base, out_dir=os.path.join(out_dir, name), **changes)
               for name, changes in variant_changes.items()}
    with stop_requests() as stop:
        for name, (label, _) in names.items():
            if name not in variants:
                continue
            folder, changes, config = os.path.join(out_dir, name), variant_changes[name], configs[name]
            os.makedirs(folder, exist_ok=True)
            with _locked(os.path.join(folder, "lock"), wait=False):
                checkpoint = os.path.join(folder, "checkpoint.pt")
                if os.path.isfile(checkpoint):  # before --time-limit skips a spent budget, and train's own checks
                    saved = read_checkpoint(checkpoint)
                    _check_trained_as(checkpoint, saved["config"], dataclasses.asdict(config))
                    _check_within_budget(name, folder, saved["step"], steps, time_limit)
                try:
                    seconds = _train_variant(config, time_limit)
                except TrainingStopped as stopped:  # its state is saved; the rows finished so far are in the table
                    raise _stopped(stopped.signum, stopped.step, name, out_dir) from None
                state = read_checkpoint(checkpoint)
                row = _read_json(os.path.join(folder, "row.json"))
                if not isinstance(row, dict) or row.get("setup") != setup or row.get("steps") != state["step"]:
                    scores = stop.unless_stopped(_scores, checkpoint, state, held_out, real_pair, device, amp, limit,
                                                 progress)
                    if scores is None:  # the next run evaluates it again
                        raise _stopped(stop.signum, state["step"], name, out_dir)
                    row = {"variant": label, "name": name, "changes": changes, "steps": state["step"],
                           "train_seconds": seconds, "setup": setup, **scores}
                    if study == "architecture":
                        row.update(features=config.features, matching=config.matching,
                                   paper=TABLE_1[(config.features, config.matching)])
                    _write_json(os.path.join(folder, "row.json"), row)
            with _locked(os.path.join(out_dir, "table.lock"), wait=True):  # one writer at a time sees every row
                report = {"study": study, "width": width, "device": str(device), "amp": amp, "budget": budget,
                          "eval": evaluation, "train": setup["train"], "rows": _finished_rows(out_dir, names, setup)}
                _write_json(os.path.join(out_dir, "table.json"), report)
                _write_text(os.path.join(out_dir, "table.md"), markdown_table(report) + "\n")
    return report


def _stopped(signum, step, name, out_dir):
    return TrainingStopped(signum, step, f"stopped at step {step} of variant {name}; its state and the finished rows "
                                         f"are in {out_dir}; run the same command to go on")


def _scores(checkpoint, state, held_out, real_pair, device, amp, limit, progress):
    """A trained variant's parameter count, held-out and Motorcycle figures and forward time."""
    model, _ = load_checkpoint(checkpoint, device, state=state)
    return {"params": count_parameters(model),
            "synthetic": evaluate(model, held_out, device, 192, amp, limit, progress=progress),
            "motorcycle": _motorcycle_metrics(model, real_pair, device, amp) if real_pair else None,
            "forward_s": _forward_seconds(model, *held_out[0][:2], device, amp)}


def _motorcycle_metrics(model, real_pair, device, amp):
    left, right, gt, valid = real_pair
    pred = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu()
    real = disparity_metrics(pred, gt, valid > 0, thresholds=(2,))
    return {"epe": real["epe"], "bad_2": real["bad_2"]}


def _finished_rows(out_dir, names, setup):
    """The rows of every variant (of `names`) in out_dir made with the given setup, in the table's order."""
    rows = (_read_json(os.path.join(out_dir, name, "row.json")) for name in names)
    return [row for row in rows if isinstance(row, dict) and row.get("setup") == setup]


def _scored_pixels(report):
    # a report written before --occluded scored the visible pixels
    return "all labelled pixels" if report["eval"].get("occluded", "noc") == "occ" else "visible pixels"


def markdown_table(report):
    """The table of a table.json report: for the architecture study Table 1's columns for our rows
    and the paper's and a sentence on whether the two rank the variants alike; for the data study
    the figures of each row and the noise between the full recipe's two seeds."""
    if report.get("study", "architecture") == "data":
        return _data_table(report)
    lines = [f"Width {report['width']}, {report['device']}, amp {report['amp']}; held-out synthetic pairs: "
             f"{report['eval']['pairs']} at {report['eval']['size'][1]}x{report['eval']['size'][0]}, 0-192 px, "
             f"{_scored_pixels(report)}. "
             "Paper: Scene Flow test set, after 50 epochs of Scene Flow; its own times (it trained on 1080 Tis).", "",
             "| variant | source | >1 px | >3 px | >5 px | MAE (EPE) | RMS | params | time (s) | steps | "
             "training min | Motorcycle EPE | Motorcycle >2 px |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in report["rows"]:
        s, p = row["synthetic"], row["paper"]
        real = row["motorcycle"]
        real = f"{real['epe']:.2f} | {real['bad_2']:.1f} %" if real else "– | –"
        lines.append(f"| {row['variant']} | ours | {s['bad_1']:.1f} % | {s['bad_3']:.1f} % | {s['bad_5']:.1f} % | "
                     f"{s['epe']:.2f} | {s['rms']:.2f} | {row['params'] / 1e6:.2f}M | {row['forward_s']:.2f} | "
                     f"{row['steps']} | {row['train_seconds'] / 60:.1f} | {real} |")
        lines.append(f"| | paper | {p['bad_1']} % | {p['bad_3']} % | {p['bad_5']} % | {p['mae']} | {p['rms']} | "
                     f"{p['params'] / 1e6:.1f}M | {p['time_s']} | | | | |")
    if len(report["rows"]) > 1:
        lines += ["", ranking(report["rows"])]
    return "\n".join(lines)


def ranking(rows):
    """Whether our EPE ranks the rows as the paper's MAE does, in one sentence."""
    ours = [row["variant"] for row in sorted(rows, key=lambda row: row["synthetic"]["epe"])]
    paper_order = [row["variant"] for row in sorted(rows, key=lambda row: row["paper"]["mae"])]
    verdict = "the same order as the paper's MAE" if ours == paper_order else (
        "not the paper's order, which is " + " < ".join(paper_order))
    return f"Ranked by EPE, best first: {' < '.join(ours)}: {verdict}."


def _data_table(report):
    train, budget = report["train"], report["budget"]
    length = f"{budget['steps']} steps" if budget["steps"] else f"{budget['time_limit'] / 60:g} minutes"
    start = f"from {train['init']}" if train.get("init") else "from scratch"
    lines = [f"Width {report['width']}, {report['device']}, amp {report['amp']}: each row trains {length} {start} "
             f"(crop {train['crop'][1]}x{train['crop'][0]}, batch {train['batch_size']}, lr {train['lr']:g}, "
             f"max_disp {train['max_disp']}); held-out synthetic pairs: {report['eval']['pairs']} at "
             f"{report['eval']['size'][1]}x{report['eval']['size'][0]}, 0-192 px, {_scored_pixels(report)}, rendered "
             "with every change.", "",
             "| training data | EPE | >3 px | EPE 0-48 | EPE 48-96 | EPE 96-192 | Motorcycle EPE | Motorcycle >2 px "
             "| steps | training min |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for row in report["rows"]:
        s, real = row["synthetic"], row["motorcycle"]
        bands = " | ".join(f"{s[key]['epe']:.2f}" if key in s else "–"
                           for key in ("band_0_48", "band_48_96", "band_96_192"))
        real = f"{real['epe']:.3f} | {real['bad_2']:.2f} %" if real else "– | –"
        lines.append(f"| {row['variant']} | {s['epe']:.3f} | {s['bad_3']:.2f} % | {bands} | {real} | {row['steps']} | "
                     f"{row['train_seconds'] / 60:.1f} |")
    rows = {row["name"]: row for row in report["rows"]}
    if "all" in rows and "all_other_seed" in rows:
        first, second = rows["all"], rows["all_other_seed"]
        noise = f"{abs(first['synthetic']['epe'] - second['synthetic']['epe']):.3f} px on the held-out pairs"
        if first["motorcycle"] and second["motorcycle"]:
            noise += f" and {abs(first['motorcycle']['epe'] - second['motorcycle']['epe']):.3f} px on Motorcycle"
        lines += ["", f"The full recipe's two seeds differ in EPE by {noise}, one sample of the noise of this "
                      "budget: a row closer to the first than that shows no effect, and one farther shows at most "
                      "a hint of one."]
    return "\n".join(lines)
