"""Checkpoints: the training state written atomically, read back with errors that name the file,
and the fp16 weights file that `predict`, `eval` and `demo` load.

A training checkpoint holds model, optimizer, scaler, step, RNG states, the run's config and the
seeds of the synthetic pairs its network trained on, and with --ema-decay the weight average ("ema");
a weights file holds the model (fp16: the average where the checkpoint has one), the config, the
step and those seeds. Both are dicts with "model" and "config" entries, so either loads
for inference.
"""
import os
import random

import numpy as np
import torch

from .data.io import write_atomically

__all__ = ["save_checkpoint", "read_checkpoint", "export_weights", "rng_state", "set_rng_state",
           "describe_model", "check_same_model", "synthetic_seeds"]

# the config entries that fix the network's shape (with their defaults, for checkpoints that
# predate an entry): a checkpoint only loads into the same ones
MODEL_KEYS = {"model": None, "max_disp": None, "recovery": "trilinear", "features": "multiscale",
              "matching": "multiscale"}


def rng_state():
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state):
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def _save(state, path):
    """torch.save, written whole or not at all: a crash mid-write keeps the previous file."""
    write_atomically(path, lambda temporary: torch.save(state, temporary))


def save_checkpoint(path, model, optimizer, scaler, step, config, seeds=None, average=None):
    """The whole training state; `config` is a dict (the run's TrainConfig as a dict), `seeds` the
    synthetic pairs' seeds the network trained on (see synthetic_seeds; None: the config's seed),
    `average` the model holding the weight average, if the run keeps one."""
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "scaler": scaler.state_dict() if scaler is not None else None, "step": step,
             "rng": rng_state(), "config": dict(config)}
    if average is not None:
        state["ema"] = average.state_dict()
    if seeds is not None:
        state["synthetic_seeds"] = list(seeds)
    _save(state, path)


def synthetic_seeds(state):
    """The seeds of the synthetic pairs that the network of a checkpoint or weights file trained on:
    its own run's and those of the runs whose weights it started from (--init), in that order of
    training. A file written before they were recorded names its own run's seed alone."""
    if "synthetic_seeds" in state:
        return list(state["synthetic_seeds"])
    config = state["config"]
    trained_on_synthetic = config.get("dataset", "synthetic") == "synthetic" and isinstance(config.get("seed"), int)
    return [config["seed"]] if trained_on_synthetic else []


# A checkpoint holds tensors, plain Python values and numpy's RNG state; torch.load's weights-only
# unpickler rebuilds exactly those (these globals rebuild a numpy array and nothing else), so a
# file from elsewhere cannot run code when it is loaded.
_MULTIARRAY = np._core.multiarray if hasattr(np, "_core") else np.core.multiarray  # numpy 2 / numpy 1
_NUMPY_ARRAY_GLOBALS = [_MULTIARRAY._reconstruct, np.ndarray, np.dtype, type(np.dtype(np.uint32))]


def read_checkpoint(path):
    """The dict saved at `path`. A missing file is a FileNotFoundError; a truncated, corrupt or
    foreign file a ValueError; both name the file."""
    if os.path.isdir(path):
        raise IsADirectoryError(f"checkpoint {path!r} is a folder, not a file")
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    try:
        with torch.serialization.safe_globals(_NUMPY_ARRAY_GLOBALS):
            state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # torch.load raises many kinds (UnpicklingError, RuntimeError, EOFError)
        if "Weights only load failed" in str(error) and "Unsupported global" in str(error):
            raise ValueError(f"checkpoint {path!r} holds Python objects besides tensors and plain values; they are "
                             "not loaded, since loading them could run code") from None
        raise ValueError(f"checkpoint {path!r} is corrupt, truncated or not an msdc_ext file") from None
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise ValueError(f"{path!r} is not an msdc_ext checkpoint (expected 'model' and 'config' entries)")
    config = state["config"]
    if not isinstance(config, dict) or not isinstance(config.get("model"), str) \
            or not isinstance(config.get("max_disp"), int) or not isinstance(state["model"], dict):
        raise ValueError(f"{path!r} is not an msdc_ext checkpoint (its config must name the 'model' and its "
                         "'max_disp')")
    for entry in ("model", "ema"):
        weights = state.get(entry, {})
        if not isinstance(weights, dict) or not all(isinstance(name, str) and isinstance(value, torch.Tensor)
                                                    for name, value in weights.items()):
            raise ValueError(f"{path!r} is not an msdc_ext checkpoint (its {entry!r} entry must map names to tensors)")
    seeds = state.get("synthetic_seeds", [])
    if not isinstance(seeds, list) or not all(isinstance(seed, int) and not isinstance(seed, bool) for seed in seeds):
        raise ValueError(f"{path!r} is not an msdc_ext checkpoint (its 'synthetic_seeds' must be a list of ints)")
    return state


def describe_model(config):
    """"model 'compact', max_disp 192" for a config dict, with its variant when it is not the paper's."""
    text = f"model {config.get('model')!r}, max_disp {config.get('max_disp')}"
    variant = [f"{key} {config[key]!r}" for key in ("features", "matching")
               if config.get(key, "multiscale") != "multiscale"]
    return ", ".join([text, *variant])


def check_same_model(path, saved_config, config, keys=tuple(MODEL_KEYS), same_weights=False):
    """A ValueError unless the checkpoint at `path` was trained with the network that `config` asks
    for (its `keys`: the 3D convs share their weights across disparities, so initialising from
    another max_disp leaves "max_disp" out). With `same_weights` the recovery need only have the same
    weights: the trilinear and cubic heads have none, so either initialises the other."""
    def entry(c, key):
        value = c.get(key, MODEL_KEYS[key])
        return value == "deconv" if same_weights and key == "recovery" else value

    if any(entry(saved_config, key) != entry(config, key) for key in keys):
        raise ValueError(f"checkpoint {path!r} was trained with {describe_model(saved_config)}, recovery "
                         f"{saved_config.get('recovery', 'trilinear')!r}; this run asks for {describe_model(config)}, "
                         f"recovery {config.get('recovery', 'trilinear')!r}")


def export_weights(checkpoint_path, weights_path):
    """The model of a training checkpoint as an fp16 weights file (about half the size of the fp32
    weights, a sixth of the checkpoint), with its config, step and synthetic seeds: the weight
    average where the run kept one, else the weights as trained."""
    state = read_checkpoint(checkpoint_path)
    model = {k: v.half() if v.is_floating_point() else v for k, v in state.get("ema", state["model"]).items()}
    _save({"model": model, "config": state["config"], "step": state.get("step"),
           "synthetic_seeds": synthetic_seeds(state)}, weights_path)
