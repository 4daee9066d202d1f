"""Training loop for MSDC-Net: `python -m msdc_ext train`, on one device or under torchrun (DDP).

The paper's recipe by default: Adam (lr 1e-3, betas 0.9/0.999), random 256x512 crops, max_disp 192,
the smooth-L1 loss with its critical point at 3, batch 8, a constant lr (`--lr-milestones 8000 9000`
gives a step decay instead). Options are fields of `TrainConfig`,
given on the command line (`--batch-size 4`) or in a YAML/JSON file (`--config run.yaml`); the
command line wins. A run writes into `out_dir`:

    checkpoint.pt         model, optimizer, scaler, step, RNG states, config (written atomically)
    config.json           the resolved configuration
    metrics.jsonl         one JSON line per log and evaluation
    tensorboard/          scalars and colour disparity images (when tensorboard is installed)

`--resume auto` continues from out_dir/checkpoint.pt (or `--resume PATH`) at the exact step, with
the same data order and RNG state (bitwise the same run on the CPU with `--workers 0`; cuDNN's
convolution backward is not bitwise reproducible).
"""
import dataclasses
import json
import math
import os
import random
import time
from dataclasses import dataclass, field

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Sampler

from .data import datasets
from .data.io import colorize_disparity
from .data.synthetic import SyntheticConfig
from .data.transforms import StereoTransform
from .losses import labelled_mask, msdc_smooth_l1
from .metrics import disparity_metrics
from .models import MSDCNet, crop_to, msdcnet_compact, msdcnet_small, pad_to_multiple

__all__ = ["TrainConfig", "train", "learning_rate", "build_model", "load_checkpoint", "predict_disparity", "evaluate"]

MODEL_PRESETS = {"paper": MSDCNet, "compact": msdcnet_compact, "small": msdcnet_small}


@dataclass
class TrainConfig:
    out_dir: str = "runs/msdcnet"
    # data: "synthetic" renders pairs on the fly; "sceneflow" / "kitti2015" / "kitti2012" read data_root
    dataset: str = "synthetic"
    data_root: str = ""
    train_size: int = 200_000  # synthetic pairs in the training set (rendered on demand)
    val_size: int = 64  # synthetic validation pairs, rendered from a disjoint seed
    crop: tuple = (256, 512)
    photometric: bool = True
    flip_prob: float = 0.0
    # model
    model: str = "paper"  # "paper" (4.7M parameters), "compact" (0.2M, CPU-trainable) or "small" (tests)
    max_disp: int = 192
    recovery: str = "trilinear"
    ops: str = "ext"
    sync_bn: bool = False
    # optimisation
    batch_size: int = 8  # per process
    lr: float = 1e-3
    # step decay, as PSMNet / GwcNet fine-tune: lr * lr_decay**k after the k-th milestone step.
    # The paper keeps lr constant (no milestones, the default).
    lr_milestones: tuple[int, ...] = ()
    lr_decay: float = 0.1
    betas: tuple = (0.9, 0.999)
    steps: int = 100_000
    amp: str = "bf16"  # "bf16", "fp16" (with a GradScaler) or "none"
    compile: bool = False
    cudnn_benchmark: bool = True
    grad_clip: float = 0.0  # 0: off
    # bookkeeping
    seed: int = 0
    workers: int = 4
    device: str = ""  # default: cuda if available, else cpu
    log_every: int = 20
    eval_every: int = 1000
    checkpoint_every: int = 500
    image_every: int = 1000
    tensorboard: bool = True
    progress: bool = True
    resume: str = ""  # "auto" (out_dir/checkpoint.pt if present), a path, or "" (start fresh)
    time_limit: float = 0.0  # seconds; > 0 stops early with a checkpoint (for time-boxed machines)
    extra: dict = field(default_factory=dict)  # free-form notes kept in config.json

    def __post_init__(self):
        self.crop, self.betas, self.lr_milestones = tuple(self.crop), tuple(self.betas), tuple(self.lr_milestones)
        checks = [
            (self.dataset in ("synthetic", "sceneflow", "kitti2015", "kitti2012"),
             f"dataset must be synthetic, sceneflow, kitti2015 or kitti2012, got {self.dataset!r}"),
            (self.dataset == "synthetic" or self.data_root, f"data_root is required for dataset {self.dataset!r}"),
            (self.model in MODEL_PRESETS, f"model must be one of {sorted(MODEL_PRESETS)}, got {self.model!r}"),
            (self.amp in ("bf16", "fp16", "none"), f"amp must be bf16, fp16 or none, got {self.amp!r}"),
            (len(self.crop) == 2 and all(c > 0 and c % MSDCNet.multiple == 0 for c in self.crop),
             f"crop must be (height, width), multiples of {MSDCNet.multiple}, got {self.crop}"),
            (self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}"),
            (self.steps > 0, f"steps must be positive, got {self.steps}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (all(isinstance(m, int) and m > 0 for m in self.lr_milestones)
             and list(self.lr_milestones) == sorted(set(self.lr_milestones)),
             f"lr_milestones must be increasing positive step numbers, got {self.lr_milestones}"),
            (0 < self.lr_decay <= 1, f"lr_decay must be in (0, 1], got {self.lr_decay}"),
            (self.train_size > 0 and self.val_size >= 0, "train_size must be positive and val_size >= 0"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
            (min(self.log_every, self.eval_every, self.checkpoint_every, self.image_every) > 0,
             "log_every, eval_every, checkpoint_every and image_every must be positive"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)

    @classmethod
    def from_file(cls, path, **overrides):
        """A YAML (.yaml/.yml) or JSON file of TrainConfig fields, with `overrides` on top."""
        with open(path) as f:
            if path.endswith((".yaml", ".yml")):
                import yaml

                values = yaml.safe_load(f) or {}
            else:
                values = json.load(f)
        if not isinstance(values, dict):
            raise ValueError(f"{path}: expected a mapping of TrainConfig fields")
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{path}: unknown TrainConfig fields {sorted(unknown)}")
        values.update(overrides)
        return cls(**values)


def learning_rate(config, step):
    """The lr for the update that takes the run from `step` to step + 1. A function of the step
    alone, so a resumed run follows the schedule, and a changed --lr wins over the one saved
    in the optimizer state."""
    return config.lr * config.lr_decay ** sum(step >= m for m in config.lr_milestones)


def build_model(config):
    return MODEL_PRESETS[config["model"]](max_disp=config["max_disp"], recovery=config["recovery"],
                                          ops=config.get("ops", "ext"))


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


def _datasets(config):
    transform = StereoTransform(crop=config.crop, photometric=config.photometric)
    if config.dataset == "synthetic":
        # rendered at the crop size: the crop is then the identity and costs nothing
        synthetic = SyntheticConfig(height=config.crop[0], width=config.crop[1], max_disp=config.max_disp)
        train = datasets.Synthetic(config.train_size, synthetic, seed=config.seed, transform=transform,
                                   flip_prob=config.flip_prob)
        val = datasets.Synthetic(config.val_size, synthetic, seed=config.seed + 1) if config.val_size else None
        return train, val
    if config.dataset == "sceneflow":
        return (datasets.SceneFlow(config.data_root, "train", transform=transform, flip_prob=config.flip_prob),
                datasets.SceneFlow(config.data_root, "test"))
    kitti = datasets.KITTI2015 if config.dataset == "kitti2015" else datasets.KITTI2012
    return kitti(config.data_root, "train", transform=transform), kitti(config.data_root, "val")


def _rng_state():
    state = {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def _set_rng_state(state):
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def save_checkpoint(path, model, optimizer, scaler, step, config):
    """torch.save to a temporary file in the same folder, then an atomic rename: a crash mid-write
    leaves the previous checkpoint intact."""
    state = {"model": model.state_dict(), "optimizer": optimizer.state_dict(),
             "scaler": scaler.state_dict() if scaler is not None else None, "step": step,
             "rng": _rng_state(), "config": dataclasses.asdict(config)}
    temporary = f"{path}.tmp.{os.getpid()}"
    torch.save(state, temporary)
    os.replace(temporary, path)


def load_checkpoint(path, device="cpu"):
    """A training checkpoint or a shipped weights file -> (model in eval mode, config dict)."""
    if not os.path.isfile(path):
        raise FileNotFoundError(f"checkpoint {path!r} does not exist")
    state = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or "model" not in state or "config" not in state:
        raise ValueError(f"{path!r} is not an msdc_ext checkpoint (expected 'model' and 'config' entries)")
    model = build_model(state["config"])
    model.load_state_dict({k: v.float() if v.is_floating_point() else v for k, v in state["model"].items()})
    return model.to(device).eval(), state["config"]


@torch.no_grad()
def predict_disparity(model, left, right, amp="none"):
    """Disparity [B, H, W] for images [B, 3, H, W] of any size: padded to the network's multiple
    and cropped back."""
    left_padded, size = pad_to_multiple(left)
    right_padded, _ = pad_to_multiple(right)
    with torch.autocast(left.device.type, dtype=torch.bfloat16 if amp == "bf16" else torch.float16,
                        enabled=amp != "none"):
        disparity = model(left_padded, right_padded)
    return crop_to(disparity.float(), size)


def evaluate(model, dataset, device, max_disp, amp="none", limit=None):
    """Table 1 metrics (>1/3/5 px, MAE, RMS, EPE) over all labelled pixels (0 < gt < max_disp and
    the dataset's valid mask) of the first `limit` items."""
    was_training = model.training
    model.eval()
    errors, truths = [], []
    for index in range(len(dataset) if limit is None else min(limit, len(dataset))):
        left, right, gt, valid = dataset[index]
        pred = predict_disparity(model, left[None].to(device), right[None].to(device), amp)[0].cpu()
        mask = labelled_mask(gt, max_disp, valid)
        errors.append(pred[mask])
        truths.append(gt[mask])
    model.train(was_training)
    if not errors:
        return {}
    return disparity_metrics(torch.cat(errors), torch.cat(truths), thresholds=(1, 2, 3, 5))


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
            try:
                from tqdm import tqdm

                self.bar = tqdm(total=config.steps, initial=start_step, dynamic_ncols=True)
            except ImportError:
                pass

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

    def progress(self, steps, text):
        if self.bar is not None:
            self.bar.update(steps)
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


def _distributed(device):
    """(rank, world_size) from torchrun's environment; initialises the process group with the
    backend that suits the training device (gloo for --device cpu, even where CUDA is present)."""
    if "LOCAL_RANK" not in os.environ:  # not launched by torchrun: one process, no process group
        return 0, 1
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return int(os.environ["RANK"]), int(os.environ.get("WORLD_SIZE", "1"))


def train(config):
    """Runs (or resumes) training; returns the final step's metrics dict."""
    local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    device = torch.device(config.device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if device.type == "cuda" and device.index is None:  # one GPU per torchrun process
        device = torch.device("cuda", local_rank)
    rank, world_size = _distributed(device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
        torch.backends.cudnn.benchmark = config.cudnn_benchmark
    os.makedirs(config.out_dir, exist_ok=True)
    checkpoint_path = os.path.join(config.out_dir, "checkpoint.pt")
    resume_path = checkpoint_path if config.resume == "auto" else config.resume
    resuming = bool(resume_path) and os.path.isfile(resume_path)
    if config.resume and config.resume != "auto" and not resuming:
        raise FileNotFoundError(f"resume: checkpoint {config.resume!r} does not exist")

    torch.manual_seed(config.seed + rank)
    np.random.seed(config.seed + rank)
    random.seed(config.seed + rank)
    model = build_model(dataclasses.asdict(config)).to(device)
    if config.sync_bn and dist.is_initialized():
        model = torch.nn.SyncBatchNorm.convert_sync_batchnorm(model)
    optimizer = torch.optim.Adam(model.parameters(), lr=config.lr, betas=config.betas)
    scaler = torch.amp.GradScaler(device.type) if config.amp == "fp16" else None
    step, state = 0, None
    if resuming:
        state = torch.load(resume_path, map_location="cpu", weights_only=False)
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if scaler is not None and state["scaler"] is not None:
            scaler.load_state_dict(state["scaler"])
        step = state["step"]
    if rank == 0:
        with open(os.path.join(config.out_dir, "config.json"), "w") as f:
            json.dump(dataclasses.asdict(config), f, indent=1)

    train_set, val_set = _datasets(config)
    sampler = ShardedShuffle(len(train_set), config.seed, rank, world_size, start=step * config.batch_size)
    loader = DataLoader(train_set, batch_size=config.batch_size, sampler=sampler, num_workers=config.workers,
                        pin_memory=device.type == "cuda", persistent_workers=config.workers > 0,
                        prefetch_factor=4 if config.workers > 0 else None, drop_last=True)
    # under torchrun even one process goes through DDP, so a 1-GPU launch tests the multi-GPU path
    net = DistributedDataParallel(model, device_ids=[device.index] if device.type == "cuda" else None) \
        if dist.is_initialized() else model
    forward = torch.compile(net) if config.compile else net
    amp_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(config.amp)
    logger = _Logger(config, step, enabled=rank == 0)
    model.train()
    batches = iter(loader)  # draws the workers' base seed from the RNG, as the first run did at step 0
    if state is not None:
        # restored after that draw: with workers=0 a resumed run repeats an uninterrupted one exactly;
        # with workers the data order is the same and the augmentation streams restart
        _set_rng_state(state["rng"])
    window_loss, window_steps, window_start, last = 0.0, 0, time.perf_counter(), {}
    started = time.perf_counter()

    def window_mean_loss():
        """The mean loss since the last log (one host sync); called before every checkpoint, so
        none can keep weights that a non-finite loss has already spoiled."""
        mean = window_loss.item() / window_steps if window_steps else float("nan")
        if window_steps and not math.isfinite(mean):
            raise FloatingPointError(f"loss is {mean} by step {step}; stopping (last checkpoint kept)")
        return mean

    try:
        while step < config.steps:
            out_of_time = config.time_limit > 0 and time.perf_counter() - started > config.time_limit
            if config.time_limit > 0 and world_size > 1:  # rank 0 decides, so no rank waits alone
                flag = torch.tensor([int(out_of_time)], device=device)
                dist.broadcast(flag, 0)
                out_of_time = bool(flag.item())
            if out_of_time:
                window_mean_loss()
                if rank == 0:
                    save_checkpoint(checkpoint_path, model, optimizer, scaler, step, config)
                    print(f"msdc_ext train: time limit reached at step {step}; checkpoint saved", flush=True)
                break
            left, right, gt, valid = (t.to(device, non_blocking=True) for t in next(batches))
            with torch.autocast(device.type, dtype=amp_dtype or torch.float32, enabled=amp_dtype is not None):
                pred = forward(left, right)
            loss = msdc_smooth_l1(pred.float(), gt, config.max_disp, valid)
            optimizer.zero_grad(set_to_none=True)
            for group in optimizer.param_groups:
                group["lr"] = learning_rate(config, step)
            if scaler is not None:
                scaler.scale(loss).backward()
                scaler.unscale_(optimizer)
            else:
                loss.backward()
            if config.grad_clip > 0:
                torch.nn.utils.clip_grad_norm_(model.parameters(), config.grad_clip)
            if scaler is not None:
                scaler.step(optimizer)
                scaler.update()
            else:
                optimizer.step()
            step += 1
            window_loss = window_loss + loss.detach()  # summed on the device: no sync per step
            window_steps += 1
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
                logger.progress(window_steps, f"step {step} loss {last['loss']:.3f} "
                                              f"{last['samples_per_s']:.1f} samples/s")
                window_loss, window_steps, window_start = 0.0, 0, time.perf_counter()
            if step % config.checkpoint_every == 0 or step == config.steps:
                if rank == 0:
                    save_checkpoint(checkpoint_path, model, optimizer, scaler, step, config)
            if val_set is not None and (step % config.eval_every == 0 or step == config.steps):
                if rank == 0:
                    metrics = evaluate(model, val_set, device, config.max_disp, config.amp)
                    logger.scalars(step, metrics, "val")
                    last.update({f"val_{k}": v for k, v in metrics.items()})
                    if step % config.image_every == 0 or step == config.steps:
                        left_v, right_v, gt_v, _ = val_set[0]
                        model.eval()  # a training-mode forward would move the BN statistics
                        pred_v = predict_disparity(model, left_v[None].to(device), right_v[None].to(device),
                                                   config.amp)[0]
                        model.train()
                        logger.image(step, "val/prediction", pred_v, config.max_disp)
                        logger.image(step, "val/ground_truth", gt_v, config.max_disp)
                if world_size > 1:
                    dist.barrier()
    finally:
        logger.close()
    return last


def main(args):
    """Entry for `python -m msdc_ext train`: args.config (file) plus command-line overrides."""
    overrides = {k: v for k, v in vars(args).items() if k in {f.name for f in dataclasses.fields(TrainConfig)}
                 and v is not None}
    config = TrainConfig.from_file(args.config, **overrides) if args.config else TrainConfig(**overrides)
    result = train(config)
    if int(os.environ.get("RANK", "0")) == 0:
        print(json.dumps({"final": result}))
    if dist.is_initialized():
        dist.destroy_process_group()
