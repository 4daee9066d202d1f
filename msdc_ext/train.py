"""Training loop for MSDC-Net: `python -m msdc_ext train`, on one device or under torchrun (DDP).

The paper's recipe by default: Adam (lr 1e-3, betas 0.9/0.999), random 256x512 crops, max_disp 192,
the smooth-L1 loss with its critical point at 3, batch 8, a constant lr (`--lr-milestones 8000 9000`
gives a step decay instead). Options are fields of `msdc_ext.config.TrainConfig`, given on the
command line (`--batch-size 4`) or in a YAML/JSON file (`--config run.yaml`); the command line
wins. A run writes into `out_dir`:

    checkpoint.pt         model, optimizer, scaler, step, RNG states, config (written atomically)
    config.json           the resolved configuration
    metrics.jsonl         one JSON line per log and evaluation
    tensorboard/          scalars and colour disparity images (when tensorboard is installed)

`--resume auto` continues from out_dir/checkpoint.pt (or `--resume PATH`) at the exact step; a run that does
not resume refuses an out_dir that holds a checkpoint.pt, rather than write over it. Every
training pair's rendering and augmentation are seeded by its place in the data stream, so a
resumed run sees exactly the pairs an uninterrupted one would, whatever the number of workers.
On the CPU in fp32 (the default there) the resumed run is bitwise the uninterrupted one; cuDNN's
convolution backward is not bitwise reproducible.

A CPU-trainable recipe (the compact network at the paper's range, about 2 pairs/s on 2 cores):

    python -m msdc_ext train --model compact --crop 128 256 --batch-size 4 --workers 1 \
        --out-dir runs/compact --time-limit 3600 --resume auto
"""
import copy
import dataclasses
import itertools
import json
import math
import os
import random
import time

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, Sampler

from .checkpoint import (
    check_same_model,
    describe_model,
    read_checkpoint,
    save_checkpoint,
    set_rng_state,
    synthetic_seeds,
)
from .config import TrainConfig, as_saved_now
from .data.datasets import check_held_out_is_new, held_out_seed, make_dataset
from .data.io import colorize_disparity, writable_folder
from .data.transforms import StereoTransform
from .inference import build_model, evaluate, predict_disparity
from .losses import msdc_smooth_l1
from .runtime import Autocast, autocast, progress_bar, resolve_amp, resolve_device
from .stopping import TrainingStopped, ignore_stop_signals, stop_requests

__all__ = ["TrainConfig", "train", "train_step", "training_datasets", "training_loader", "device_batches",
           "data_device", "learning_rate", "ShardedShuffle"]


def learning_rate(config, step):
    """The lr for the update that takes the run from `step` to step + 1: the step decay, or the cosine one
    over --steps, ramped up over the first --lr-warmup steps. A function of the step alone, so a resumed run
    follows the schedule, and a changed --lr wins over the one saved in the optimizer state."""
    if config.lr_schedule == "cosine":
        progress = min(step / config.steps, 1.0)
        lr = config.lr_min + (config.lr - config.lr_min) * (1 + math.cos(math.pi * progress)) / 2
    else:
        lr = config.lr * config.lr_decay ** sum(step >= m for m in config.lr_milestones)
    return lr * min(1.0, (step + 1) / config.lr_warmup) if config.lr_warmup else lr


class ShardedShuffle(Sampler):
    """An endless stream of dataset indices: a fresh permutation per epoch (seeded by seed and
    epoch), this rank's share of it, starting at `start` samples into the stream. Resuming at
    step s with start = s * batch_size replays exactly the data an uninterrupted run would see."""

    def __init__(self, length, seed, rank=0, world_size=1, start=0):
        self.length, self.seed, self.rank, self.world_size, self.start = length, seed, rank, world_size, start
        self.per_rank = length // world_size
        if self.per_rank == 0:
            raise ValueError(f"dataset of {length} items is too small for {world_size} processes")

    def __iter__(self):
        epoch, offset = divmod(self.start, self.per_rank)
        while True:
            generator = torch.Generator().manual_seed(self.seed * 100_003 + epoch)
            order = torch.randperm(self.length, generator=generator)[self.rank::self.world_size][: self.per_rank]
            yield from order[offset:].tolist()
            epoch, offset = epoch + 1, 0


class _SeededStream(Sampler):
    """ShardedShuffle's indices, each paired with a seed fixed by (seed, rank, place in the stream)."""

    def __init__(self, shuffle):
        self.shuffle = shuffle

    def __iter__(self):
        # the augmentation seeds of (seed, rank); these factors are not PAIRS_PER_SEED's layout of the
        # rendered pairs, and changing them would change every run's augmentation
        base = (self.shuffle.seed * 1_000_003 + self.shuffle.rank) * 1_000_000_007
        for offset, index in enumerate(self.shuffle):
            yield index, (base + self.shuffle.start + offset) % 2**63


class _SeededItems(Dataset):
    """Loads item (index, seed) with torch's global RNG seeded for it, in a forked RNG state: the
    augmentation of every pair is then fixed by its place in the stream, in any worker."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, item):
        index, seed = item
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            return self.dataset[index]


def training_datasets(config):
    """(train, val or None) for a TrainConfig: training pairs cropped and augmented."""
    transform = StereoTransform(crop=config.crop, photometric=config.photometric, eraser_prob=config.eraser_prob,
                                vertical_shift=config.vertical_shift)
    # synthetic pairs are rendered at the crop size: the crop is then the identity and costs nothing
    common = dict(synthetic=config.synthetic_config(), seed=config.seed, occluded=config.occluded)
    train = make_dataset(config.dataset, config.data_root, "train", transform=transform, flip_prob=config.flip_prob,
                         size=config.train_size, **common)
    if config.dataset == "synthetic" and not config.val_size:
        return train, None
    split = {"sceneflow": "test", "synthetic": "val"}.get(config.dataset, "val")
    return train, make_dataset(config.dataset, config.data_root, split, size=config.val_size, **common)


def training_loader(train_set, config, step=0, rank=0, world_size=1, pin_memory=False):
    """The batches of a TrainConfig's data stream from `step` on, for one rank, endlessly: the same
    pairs and augmentation however many worker processes render them (each on one thread)."""
    stream = _SeededStream(ShardedShuffle(len(train_set), config.seed, rank, world_size,
                                          start=step * config.batch_size))
    return DataLoader(_SeededItems(train_set), batch_size=config.batch_size, sampler=stream,
                      num_workers=config.workers, pin_memory=pin_memory, persistent_workers=config.workers > 0,
                      prefetch_factor=4 if config.workers > 0 else None, drop_last=True,
                      worker_init_fn=ignore_stop_signals if config.workers > 0 else None)


class _DrawnItems(Dataset):
    """Item (index, seed) of a synthetic stream as Synthetic.draw_item draws it: a DataLoader worker's share of
    device_batches."""

    def __init__(self, dataset):
        self.dataset = dataset

    def __len__(self):
        return len(self.dataset)

    def __getitem__(self, item):
        return self.dataset.draw_item(item)


# device_batches renders this many pairs in one call on a GPU: at a training batch of 8 the renderer's launches,
# not its kernels, would set its pace
RENDER_AHEAD_PAIRS = 128


def device_batches(train_set, config, step, device, rank=0, world_size=1, fused=None, ahead=None):
    """The batches of training_loader's stream from `step` on, rendered and augmented on `device` in this process
    (synthetic pairs only), `ahead` pairs (whole batches, at least one; by default RENDER_AHEAD_PAIRS on CUDA, a
    batch elsewhere) in one call: the same pairs, flips and augmentation, but for the sensor noise, which is drawn
    on the device. config.workers DataLoader workers draw the scenes (on the CPU) meanwhile. `fused`:
    render_scenes' (None: on CUDA)."""
    stream = _SeededStream(ShardedShuffle(len(train_set), config.seed, rank, world_size,
                                          start=step * config.batch_size))
    # a generator of its own: the loader draws its workers' base seed when the first batch is asked for, which must
    # not take a number from the global RNG that a resumed run has just restored
    drawn = iter(DataLoader(_DrawnItems(train_set), batch_size=config.batch_size, sampler=stream, collate_fn=list,
                            num_workers=config.workers, persistent_workers=config.workers > 0,
                            prefetch_factor=2 if config.workers > 0 else None, drop_last=True,
                            worker_init_fn=ignore_stop_signals if config.workers > 0 else None,
                            generator=torch.Generator().manual_seed(config.seed)))
    if ahead is None:
        ahead = RENDER_AHEAD_PAIRS if torch.device(device).type == "cuda" else config.batch_size
    batches_per_render = max(1, ahead // config.batch_size)
    while batches := list(itertools.islice(drawn, batches_per_render)):
        rendered = train_set.render_items([item for batch in batches for item in batch], device, fused)
        for first in range(0, len(batches) * config.batch_size, config.batch_size):
            yield tuple(tensor[first:first + config.batch_size] for tensor in rendered)


def data_device(config, device):
    """Where a run's training pairs are rendered: config.data_device, or by default the GPU when training on one
    (synthetic pairs only), else the CPU's DataLoader workers."""
    if config.data_device == "cuda" and device.type != "cuda":
        raise ValueError(f"data_device: the pairs can be rendered on the GPU only when training on one, not on "
                         f"{device}")
    if config.data_device:
        return torch.device(device if config.data_device == "cuda" else "cpu")
    return device if device.type == "cuda" and config.dataset == "synthetic" else torch.device("cpu")


def train_step(forward, parameters, optimizer, scaler, left, right, gt, valid, max_disp, amp, lr=None,
               grad_clip=0.0):
    """One training step: forward (under `amp`, a resolved mode), the paper's loss, backward and an
    Adam update at `lr` (None keeps the optimizer's). Returns the loss as a detached device tensor,
    so that the caller decides when to sync."""
    with autocast(left.device, amp):
        pred = forward(left, right)
    loss = msdc_smooth_l1(pred.float(), gt, max_disp, valid)
    optimizer.zero_grad(set_to_none=True)
    if lr is not None:
        for group in optimizer.param_groups:
            group["lr"] = lr
    if scaler is not None:
        scaler.scale(loss).backward()
        scaler.unscale_(optimizer)
    else:
        loss.backward()
    if grad_clip > 0:
        torch.nn.utils.clip_grad_norm_(parameters, grad_clip)
    if scaler is not None:
        scaler.step(optimizer)
        scaler.update()
    else:
        optimizer.step()
    return loss.detach()


class _Logger:
    """metrics.jsonl, TensorBoard (optional) and the progress bar, on rank 0 only."""

    def __init__(self, config, start_step, enabled):
        self.enabled, self.writer, self.bar = enabled, None, None
        if not enabled:
            return
        self.jsonl = open(os.path.join(config.out_dir, "metrics.jsonl"), "a")
        if config.tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter

                self.writer = SummaryWriter(os.path.join(config.out_dir, "tensorboard"), purge_step=start_step)
            except ImportError:
                print("msdc_ext train: tensorboard is not installed; logging to metrics.jsonl only")
        if config.progress:
            self.bar = progress_bar(config.steps, "training", initial=start_step)

    def scalars(self, step, values, prefix):
        if not self.enabled:
            return
        self.jsonl.write(json.dumps({"step": step, "kind": prefix, **values}) + "\n")
        self.jsonl.flush()
        if self.writer is not None:
            for key, value in values.items():
                self.writer.add_scalar(f"{prefix}/{key}", value, step)

    def image(self, step, tag, disparity, max_disp):
        if self.writer is not None:
            rgb = colorize_disparity(disparity.cpu().numpy(), max_disp)[..., ::-1].copy()  # BGR -> RGB
            self.writer.add_image(tag, rgb, step, dataformats="HWC")

    def step_done(self):
        if self.bar is not None:
            self.bar.update(1)

    def progress(self, text):
        if self.bar is not None:
            self.bar.set_postfix_str(text)
        elif self.enabled and text:
            print(text, flush=True)

    def close(self):
        if self.bar is not None:
            self.bar.close()
        if self.writer is not None:
            self.writer.close()
        if self.enabled:
            self.jsonl.close()


# what fixes which pairs a step sees: a resumed run must keep them to replay the same stream
DATA_STREAM_KEYS = ("dataset", "data_root", "train_size", "crop", "batch_size", "seed", "synthetic")


def _check_same_data_stream(path, saved_config, config):
    saved_config = as_saved_now(saved_config)
    changed = [f"{key} {saved_config.get(key)!r} -> {config[key]!r}" for key in DATA_STREAM_KEYS
               if key in saved_config and _as_saved(saved_config[key]) != _as_saved(config[key])]
    if changed:
        raise ValueError(f"resume: checkpoint {path!r} was trained on another data stream ({', '.join(changed)}); "
                         "resume with the same options, or start a new --out-dir with --init to fine-tune")


def _as_saved(value):
    return list(value) if isinstance(value, (list, tuple)) else value


def _distributed(device):
    """(rank, world_size) from torchrun's environment; initialises the process group with the
    backend that suits the training device (gloo for --device cpu, even where CUDA is present)."""
    if "LOCAL_RANK" not in os.environ:  # not launched by torchrun: one process, no process group
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return int(os.environ["RANK"]), int(os.environ.get("WORLD_SIZE", "1"))


def _device(config):
    device = resolve_device(config.device)
    if device.type == "cuda" and device.index is None:  # one GPU per torchrun process
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return device


class WeightAverage:
    """An exponential moving average of a model's weights and floating buffers (BatchNorm's statistics), kept in a
    copy of the model: after each step, average = decay * average + (1 - decay) * weights. Integer buffers (the
    steps BatchNorm counted) follow the model's. Constant-lr training is good to ship at any step this way, which a
    campaign of time-boxed legs needs."""

    def __init__(self, model, decay):
        self.decay = decay
        self.model = copy.deepcopy(model)
        self.model.requires_grad_(False)
        self.model.eval()
        # load_state_dict copies in place, so these pairs hold across a resume
        averages, current = self.model.state_dict(keep_vars=True), model.state_dict(keep_vars=True)
        pairs = [(averages[k].data, current[k].data) for k in averages]
        self._floating = [list(side) for side in zip(*[p for p in pairs if p[0].is_floating_point()])]
        self._counts = [p for p in pairs if not p[0].is_floating_point()]

    @torch.no_grad()
    def update(self):
        """One step of the average, after an optimizer step of the model it was built from."""
        torch._foreach_lerp_(*self._floating, 1 - self.decay)
        for average, value in self._counts:
            average.copy_(value)


def train(config):
    """Runs (or resumes) training; returns the last logged metrics with the final "step".

    Everything that can be wrong with the request (the config, the device, a checkpoint to resume
    that is missing, corrupt or of another network) is found before anything is written. SIGINT or
    SIGTERM stops the run after the step in flight (under torchrun every rank after the same step)
    with its checkpoint written, as --resume auto reads it, and raises stopping.TrainingStopped; a
    validation under way is abandoned at once."""
    with stop_requests() as stop:
        return _train(config, stop)


def _train(config, stop):
    device = _device(config)
    amp = resolve_amp(config.amp, device)
    render_on = data_device(config, device)
    checkpoint_path = os.path.join(config.out_dir, "checkpoint.pt")
    resume_path = checkpoint_path if config.resume == "auto" else config.resume
    if config.resume and config.resume != "auto" and not os.path.isfile(resume_path):
        raise FileNotFoundError(f"resume: checkpoint {config.resume!r} does not exist")
    if os.path.isfile(checkpoint_path) and not (resume_path and os.path.samefile(resume_path, checkpoint_path)):
        # the run would write over it: another run's state, lost if --resume auto was forgotten
        raise FileExistsError(f"--out-dir {config.out_dir!r} already holds a run's checkpoint.pt; --resume auto goes "
                              "on from it, or give another --out-dir")
    state = read_checkpoint(resume_path) if resume_path and os.path.isfile(resume_path) else None
    run_config = dataclasses.asdict(config)
    if state is not None and not {"optimizer", "scaler", "step", "rng"} <= set(state):
        raise ValueError(f"resume: {resume_path!r} is a weights file, without the training state to resume; --init "
                         "starts a run from its weights, in an --out-dir of its own")
    if state is not None:
        check_same_model(resume_path, state["config"], run_config)
        _check_same_data_stream(resume_path, state["config"], run_config)
    initial = read_checkpoint(config.init) if config.init and state is None else None
    if initial is not None:
        check_same_model(config.init, initial["config"], run_config, keys=("model", "recovery", "features", "matching"),
                         same_weights=True)
    # the held-out pairs of eval, and the validation pairs here (split "val", rendered from seed + 1),
    # must be new to every run this network trained in
    goes_on_from = state if state is not None else initial
    earlier = synthetic_seeds(goes_on_from) if goes_on_from is not None else []
    seeds = list(earlier)
    if config.dataset == "synthetic" and config.val_size:
        check_held_out_is_new(seeds, config.seed, "seed", "give another --seed or --val-size 0")
    if config.dataset == "synthetic" and config.seed not in seeds:
        seeds.append(config.seed)
    rank, world_size = _distributed(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = config.cudnn_benchmark

    torch.manual_seed(config.seed + rank)
    np.random.seed(config.seed + rank)
    random.seed(config.seed + rank)
    model = build_model(run_config).to(device)
    if config.channels_last and device.type == "cuda":
        model.matching.to(memory_format=torch.channels_last_3d)
    if config.sync_bn and dist.is_initialized():
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    # on CUDA, Adam's fused kernel: the update in one pass over the parameters, not foreach's several
    fused_adam = device.type == "cuda"
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, betas=config.betas, fused=fused_adam)
    scaler = torch.amp.GradScaler(device.type) if amp == "fp16" else None
    step = 0
    if initial is not None:
        model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in initial["model"].items()})
        if rank == 0:
            print(f"msdc_ext train: initialised from {config.init} ({describe_model(initial['config'])})", flush=True)
            if config.dataset == "synthetic" and config.seed - 1 in earlier and config.seed not in earlier:
                print(f"msdc_ext train: seed {config.seed}'s training pairs are the held-out pairs of seed "
                      f"{config.seed - 1}, which {config.init} trained on; eval scores this network on seed "
                      f"{held_out_seed(seeds)}'s held-out pairs", flush=True)
    if state is not None:
        model.load_state_dict(state["model"])
        for group in state["optimizer"]["param_groups"]:  # this device's Adam, not the one that wrote the checkpoint
            group.update(fused=fused_adam, foreach=None)
        optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and state["scaler"] is not None:
            scaler.load_state_dict(state["scaler"])
        step = state["step"]
        if rank == 0:
            print(f"msdc_ext train: resumed from {resume_path} at step {step}", flush=True)
            trained_on = as_saved_now(state["config"])["occluded"]
            if trained_on != config.occluded:  # allowed, like a new lr, but never silent
                print(f"msdc_ext train: {resume_path} trained with --occluded {trained_on}; it goes on with "
                      f"--occluded {config.occluded}", flush=True)
    average = WeightAverage(model, config.ema_decay) if config.ema_decay else None
    if average is not None and state is not None:
        if "ema" in state:
            average.model.load_state_dict(state["ema"])
        elif rank == 0:
            print(f"msdc_ext train: {resume_path} holds no weight average; the average starts from its weights",
                  flush=True)
    if step >= config.steps:
        if rank == 0:
            print(f"msdc_ext train: {resume_path} is already at step {step} of --steps {config.steps}; "
                  "nothing to train", flush=True)
        return {"step": step}
    train_set, val_set = training_datasets(config)  # a missing data root fails here, before anything is written
    if rank == 0:
        writable_folder(config.out_dir, "--out-dir")
        with open(os.path.join(config.out_dir, "config.json"), "w") as f:
            json.dump(run_config, f, indent=1)
    if render_on.type == "cuda":
        batches = device_batches(train_set, config, step, render_on, rank, world_size)
    else:
        batches = iter(training_loader(train_set, config, step, rank, world_size, pin_memory=device.type == "cuda"))
    compiled = config.compile and device.type == "cuda"
    # compiled, the network enters its autocast itself (runtime.Autocast), inside DDP as torch.compile expects DDP
    network = Autocast(model, device, amp) if compiled else model
    # under torchrun even one process goes through DDP, so a 1-GPU launch tests the multi-GPU path
    net = DistributedDataParallel(network, device_ids=[device.index] if device.type == "cuda" else None) \
        if dist.is_initialized() else network
    forward = torch.compile(net) if compiled else net
    logger = _Logger(config, step, enabled=rank == 0)
    model.train()
    if state is not None:
        set_rng_state(state["rng"])
    window_loss, window_steps, window_start, last = 0.0, 0, time.perf_counter(), {}
    started = time.perf_counter()

    def window_mean_loss():
        """The mean loss since the last log (one host sync); called before every checkpoint, so
        none can keep weights that a non-finite loss has already spoiled."""
        mean = window_loss.item() / window_steps if window_steps else float("nan")
        if window_steps and not math.isfinite(mean):
            raise FloatingPointError(f"loss is {mean} by step {step}; stopping (last checkpoint kept)")
        return mean

    # the ranks agree on stopping over the CPU (gloo), so that the check waits for no GPU work
    flag_group = dist.new_group(backend="gloo") if world_size > 1 and dist.get_backend() != "gloo" else None

    def stop_now():
        """(the stop signal or 0, whether the time limit is up), the same on every rank, so that no
        rank waits alone in a collective."""
        flags = [stop.signum or 0, int(config.time_limit > 0 and time.perf_counter() - started > config.time_limit)]
        if world_size > 1:
            agreed = torch.tensor(flags)
            dist.all_reduce(agreed, op=dist.ReduceOp.MAX, group=flag_group)
            flags = agreed.tolist()
        return flags

    def stopped(signum):
        if step >= config.steps:  # the last checkpoint is written; only the final validation was cut short
            return TrainingStopped(signum, step, f"stopped at step {step}, the last, during the final validation; "
                                                 "the checkpoint is written")
        return TrainingStopped(signum, step, f"stopped at step {step}; resume with --resume auto")

    scored = average.model if average is not None else model  # the weights that export_weights ships

    def validate():
        if not config.progress:
            print(f"msdc_ext train: validating on {len(val_set)} pairs at step {step}", flush=True)
        metrics = evaluate(scored, val_set, device, config.max_disp, amp, progress=config.progress)
        logger.scalars(step, {k: v for k, v in metrics.items() if not isinstance(v, dict)}, "val")
        last.update({f"val_{k}": v for k, v in metrics.items() if not isinstance(v, dict)})
        if step % config.image_every == 0 or step == config.steps:
            left_v, right_v, gt_v, _ = val_set[0]
            was_training = scored.training
            scored.eval()  # a training-mode forward would move the BN statistics
            pred_v = predict_disparity(scored, left_v[None].to(device), right_v[None].to(device), amp)[0]
            scored.train(was_training)
            logger.image(step, "val/prediction", pred_v, config.max_disp)
            logger.image(step, "val/ground_truth", gt_v, config.max_disp)

    if compiled and rank == 0:
        print("msdc_ext train: compiling the network; the first step takes a minute or more (--no-compile: eager)",
              flush=True)
    try:
        while step < config.steps:
            signum, out_of_time = stop_now()
            if signum or out_of_time:
                window_mean_loss()
                if rank == 0:
                    save_checkpoint(checkpoint_path, model, optimizer, scaler, step, run_config, seeds,
                                    average.model if average is not None else None)
                if world_size > 1:
                    dist.barrier()  # no rank leaves before the checkpoint is written
                if signum:
                    raise stopped(signum)
                if rank == 0:
                    print(f"msdc_ext train: time limit reached at step {step}; checkpoint saved", flush=True)
                break
            left, right, gt, valid = (t.to(device, non_blocking=True) for t in next(batches))
            loss = train_step(forward, model.parameters(), optimizer, scaler, left, right, gt, valid,
                              config.max_disp, amp, lr=learning_rate(config, step), grad_clip=config.grad_clip)
            step += 1
            if average is not None:
                average.update()
            window_loss = window_loss + loss  # summed on the device: no sync per step
            window_steps += 1
            logger.step_done()
            log_now = step % config.log_every == 0 or step == config.steps
            if log_now or step % config.checkpoint_every == 0:
                mean_loss = window_mean_loss()
            if log_now:
                if device.type == "cuda":
                    torch.cuda.synchronize(device)
                elapsed = time.perf_counter() - window_start
                last = {"loss": mean_loss,
                        "samples_per_s": window_steps * config.batch_size * world_size / elapsed,
                        "lr": optimizer.param_groups[0]["lr"]}
                if device.type == "cuda":
                    last["peak_memory_gb"] = torch.cuda.max_memory_allocated(device) / 2**30
                logger.scalars(step, last, "train")
                logger.progress(f"step {step} loss {last['loss']:.3f} {last['samples_per_s']:.1f} samples/s")
                window_loss, window_steps, window_start = 0.0, 0, time.perf_counter()
            if rank == 0 and (step % config.checkpoint_every == 0 or step == config.steps):
                save_checkpoint(checkpoint_path, model, optimizer, scaler, step, run_config, seeds,
                                average.model if average is not None else None)
            if val_set is not None and (step % config.eval_every == 0 or step == config.steps):
                if rank == 0:
                    stop.unless_stopped(validate)
                    model.train()  # where a stop cut the validation short
                if world_size > 1:
                    dist.barrier()
    finally:
        logger.close()
    if stop.signum:  # during the last step or the final validation: the checkpoint is written
        raise stopped(stop.signum)
    return {**last, "step": step}


def main(config):
    """`python -m msdc_ext train` with a TrainConfig: trains, prints the final metrics (rank 0)."""
    try:
        result = train(config)
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    if int(os.environ.get("RANK", "0")) == 0 and len(result) > 1:
        print(json.dumps({"final": result}))
