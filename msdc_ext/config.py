"""The training run's options: one dataclass, whose fields are the `python -m msdc_ext train` flags
and the keys of a YAML/JSON config file. Each field carries its help text."""
import dataclasses
import json
import math
from dataclasses import dataclass, field

from .data.datasets import LABELLED_PIXELS, PAIRS_PER_SEED, check_occluded
from .data.synthetic import SyntheticConfig
from .inference import MODEL_PRESETS
from .models import RECOVERIES, MSDCNet, check_max_disp
from .runtime import AMP_MODES

__all__ = ["TrainConfig", "field_help"]


def option(default, help, choices=None):
    """A dataclass field with its help text (and allowed values) for the command line."""
    return field(default=default, metadata={"help": help, "choices": choices})


def field_help(f):
    """The help text of a TrainConfig field, with its allowed values."""
    text = f.metadata.get("help", "")
    choices = f.metadata.get("choices")
    return f"{text}; one of {', '.join(map(str, choices))}" if choices else text


def _check_type(f, value):
    """A ValueError unless `value` has the type of field f's default (ints pass for floats)."""
    default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
    if isinstance(default, bool):
        ok, kind = isinstance(value, bool), "true or false"
    elif isinstance(default, int):
        ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        kind = "a finite number"
    elif isinstance(default, str):
        ok, kind = isinstance(value, str), "a string"
    elif isinstance(default, tuple):
        element = type(default[0]) if default else int
        ok = isinstance(value, (tuple, list)) and all(
            isinstance(v, (int, float) if element is float else element) and not isinstance(v, bool)
            and math.isfinite(v) for v in value)
        ok = ok and (not default or f.name == "lr_milestones" or len(value) == len(default))
        kind = f"a list of {len(default) or 'any number of'} {'finite numbers' if element is float else 'integers'}"
    else:
        ok, kind = isinstance(value, dict), "a mapping"
    if not ok:
        raise ValueError(f"{f.name} must be {kind}, got {value!r}")


def as_saved_now(saved_config):
    """A config dict saved before fields were added, with those fields at the values its run had: no
    generator options, and on synthetic pairs the labels of visible pixels alone (the other datasets
    always read all their labelled pixels)."""
    synthetic = saved_config.get("dataset", "synthetic") == "synthetic"
    return {"synthetic": {}, "occluded": "noc" if synthetic else "occ", **saved_config}


@dataclass
class TrainConfig:
    """Options of a training run: flags of `python -m msdc_ext train`, or keys of a YAML/JSON file
    given with --config (the flags win). The paper's recipe by default: Adam at a constant lr 1e-3,
    batch 8, 256x512 crops, max_disp 192, the smooth-L1 loss.

    A run writes into --out-dir: checkpoint.pt (model, optimizer, step, RNG states, config; written
    atomically), config.json, metrics.jsonl and tensorboard/. --resume auto continues from its
    checkpoint at the exact step, with the same pairs in the same order; on the CPU in fp32 a
    resumed run is bitwise the uninterrupted one.
    """
    out_dir: str = option("runs/msdcnet", "folder for checkpoint.pt, config.json, metrics.jsonl and tensorboard/")
    # data
    dataset: str = option("synthetic", "training data: synthetic renders pairs on the fly, the others read "
                          "--data-root", ("synthetic", "sceneflow", "kitti2015", "kitti2012"))
    data_root: str = option("", "dataset folder (not needed for synthetic; refused there on the command line)")
    train_size: int = option(200_000, "synthetic pairs in the training set, rendered on demand")
    val_size: int = option(64, "synthetic validation pairs, rendered from seed + 1 (0: no validation)")
    crop: tuple = option((256, 512), "training crop, height and width, multiples of 32")
    photometric: bool = option(True, "colour jitter: the same in both views, or (20 % of pairs) different")
    flip_prob: float = option(0.0, "probability of the view-swapping horizontal flip")
    occluded: str = option("occ", "the pixels the loss and validation see, for synthetic and KITTI data: occ every "
                           "labelled one, occluded and out-of-frame ones included (as in Scene Flow's ground "
                           "truth), noc only those visible in both views", LABELLED_PIXELS)
    eraser_prob: float = option(0.5, "probability of 1-2 occluding patches in the right view")
    vertical_shift: float = option(1.0, "largest vertical misalignment of the right view in px (half the pairs; "
                                   "0: off)")
    synthetic: dict = field(default_factory=dict, metadata={
        "help": "the synthetic generator's options as KEY=VALUE, fields of msdc_ext.data.synthetic.SyntheticConfig "
                "(e.g. thin_prob=0 natural_texture_prob=0 photometric=false), for the training and validation pairs; "
                "--crop and --max-disp set their size and range"})
    # model
    model: str = option("paper", "network: paper (4.72M parameters), compact (0.37M, trainable on a CPU) or "
                        "small (for tests)", tuple(MODEL_PRESETS))
    features: str = option("multiscale", "the 2D module: the paper's multi-scale fusion, or the single-scale "
                           "ablation variant", ("multiscale", "single"))
    matching: str = option("multiscale", "the 3D module: the paper's multi-scale residual one, or the "
                           "single-scale ablation variant", ("multiscale", "single"))
    max_disp: int = option(192, "disparity range in px, a multiple of 32")
    recovery: str = option("trilinear", "scale recovery: fused trilinear upsampling + soft-argmin (the paper's), "
                           "cubic upsampling along D + soft-argmin (no periodic pull towards the 1/4 bins; builds the "
                           "full volume), or learned transposed convs", RECOVERIES)
    ops: str = option("ext", "the fused msdc_ext kernels or the pure-PyTorch references", ("ext", "reference"))
    fused_stem: bool = option(True, "compute the 3D module's first conv from the features, without the cost volume "
                              "(concat_volume_conv3d: the same network, in less memory and time; --no-fused-stem "
                              "builds the volume)")
    sync_bn: bool = option(False, "SyncBatchNorm across processes under torchrun")
    # optimisation
    batch_size: int = option(8, "pairs per step and process")
    lr: float = option(1e-3, "Adam learning rate")
    lr_milestones: tuple[int, ...] = option((), "steps after which the lr is multiplied by --lr-decay (the paper "
                                            "keeps it constant)")
    lr_decay: float = option(0.1, "lr factor at each milestone")
    lr_schedule: str = option("step", "step: --lr times --lr-decay at each of --lr-milestones; cosine: from --lr at "
                              "step 0 down to --lr-min at --steps, half a cosine (set --steps to the run's length)",
                              ("step", "cosine"))
    lr_min: float = option(1e-5, "the cosine schedule's lr at --steps")
    lr_warmup: int = option(0, "steps over which the lr ramps up linearly to the schedule's, from 1/N of it at step "
                            "0 (0: none); for a fresh Adam, e.g. a run started from --init")
    betas: tuple = option((0.9, 0.999), "Adam betas")
    steps: int = option(100_000, "total training steps")
    amp: str = option("auto", "mixed precision: auto is bf16 on CUDA and none on the CPU; fp16 adds a GradScaler",
                      AMP_MODES)
    compile: bool = option(True, "on CUDA, torch.compile the model: over twice the eager step rate, after a first "
                           "step of a minute or more (the CPU runs eager)")
    channels_last: bool = option(True, "on CUDA, the 3D module's weights and so its activations in channels_last_3d, "
                                 "cuDNN's own layout for 3D convs, which saves a layout transpose around each conv "
                                 "(no effect on the CPU)")
    cudnn_benchmark: bool = option(True, "cuDNN autotuning of the convolutions")
    grad_clip: float = option(0.0, "gradient-norm clip (0: off)")
    ema_decay: float = option(0.0, "keep an exponential moving average of the weights and BatchNorm statistics, "
                              "this much of the average kept a step (e.g. 0.999; 0: off): validation scores it, "
                              "checkpoints carry it and export_weights ships it")
    # bookkeeping
    seed: int = option(0, "seed of the model's initialisation, the data order, the augmentation and the "
                       "synthetic pairs")
    workers: int = option(4, "DataLoader worker processes (0: load in the training process); when the pairs are "
                          "rendered on the GPU, they draw the scenes")
    data_device: str = option("", "where the synthetic training pairs are rendered and augmented: cuda, up to 128 "
                              "pairs (whole batches) at a time in the training process (the pairs and augmentation "
                              "of cpu, the sensor noise drawn on the GPU), or cpu, in the DataLoader workers "
                              "(bitwise reproducible); empty: cuda when training on CUDA, else cpu",
                              ("", "cpu", "cuda"))
    device: str = option("", "cpu, cuda or cuda:N (empty: cuda if available)")
    log_every: int = option(20, "steps between log lines")
    eval_every: int = option(1000, "steps between validations")
    checkpoint_every: int = option(500, "steps between checkpoints")
    image_every: int = option(1000, "steps between disparity images in TensorBoard")
    tensorboard: bool = option(True, "write TensorBoard scalars and images")
    progress: bool = option(True, "show a progress bar")
    resume: str = option("", "auto (out_dir/checkpoint.pt if present), a checkpoint path, or empty to start fresh "
                         "(refused where out_dir holds a checkpoint.pt, which the run would write over)")
    init: str = option("", "weights to start a fresh run from (fine-tuning): a checkpoint or weights file of the "
                       "same network at any max_disp; ignored when the run resumes")
    time_limit: float = option(0.0, "seconds after which the run stops with a checkpoint (0: none)")
    extra: dict = field(default_factory=dict, metadata={"help": "free-form notes kept in config.json"})

    def __post_init__(self):
        for f in dataclasses.fields(self):
            _check_type(f, getattr(self, f.name))
        self.crop, self.betas, self.lr_milestones = tuple(self.crop), tuple(self.betas), tuple(self.lr_milestones)
        # as JSON stores them, so that a run and its config.json name the same data stream
        self.synthetic = {k: list(v) if isinstance(v, tuple) else v for k, v in self.synthetic.items()}
        for f in dataclasses.fields(self):
            choices = f.metadata.get("choices")
            if choices and getattr(self, f.name) not in choices:
                raise ValueError(f"{f.name} must be one of {', '.join(map(str, choices))}, "
                                 f"got {getattr(self, f.name)!r}")
        check_occluded(self.occluded, self.dataset)
        check_max_disp(self.max_disp)
        checks = [
            (self.dataset == "synthetic" or self.data_root, f"data_root is required for dataset {self.dataset!r}"),
            (len(self.crop) == 2 and all(c > 0 and c % MSDCNet.multiple == 0 for c in self.crop),
             f"crop must be (height, width), multiples of {MSDCNet.multiple}, got {self.crop}"),
            (self.batch_size > 0, f"batch_size must be positive, got {self.batch_size}"),
            (self.steps > 0, f"steps must be positive, got {self.steps}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (all(isinstance(m, int) and m > 0 for m in self.lr_milestones)
             and list(self.lr_milestones) == sorted(set(self.lr_milestones)),
             f"lr_milestones must be increasing positive step numbers, got {self.lr_milestones}"),
            (0 < self.lr_decay <= 1, f"lr_decay must be in (0, 1], got {self.lr_decay}"),
            (self.lr_schedule == "step" or not self.lr_milestones,
             f"lr_milestones go with the step schedule, not lr_schedule {self.lr_schedule!r}"),
            (self.lr_warmup >= 0, f"lr_warmup must be >= 0 steps, got {self.lr_warmup}"),
            (self.lr_schedule != "cosine" or 0 <= self.lr_min <= self.lr,
             f"lr_min must be in [0, lr] for the cosine schedule, got {self.lr_min} for lr {self.lr}"),
            (0 <= self.flip_prob <= 1 and 0 <= self.eraser_prob <= 1,
             f"flip_prob and eraser_prob must be in [0, 1], got {self.flip_prob} and {self.eraser_prob}"),
            (self.vertical_shift >= 0, f"vertical_shift must be >= 0, got {self.vertical_shift}"),
            (0 <= self.ema_decay < 1, f"ema_decay must be in [0, 1), got {self.ema_decay}"),
            (self.train_size > 0 and self.val_size >= 0, "train_size must be positive and val_size >= 0"),
            (self.train_size < PAIRS_PER_SEED, f"train_size must be below {PAIRS_PER_SEED:,} (the held-out "
                                               f"pairs' seeds start there), got {self.train_size}"),
            (self.workers >= 0, f"workers must be >= 0, got {self.workers}"),
            (min(self.log_every, self.eval_every, self.checkpoint_every, self.image_every) > 0,
             "log_every, eval_every, checkpoint_every and image_every must be positive"),
            (self.time_limit >= 0 and self.grad_clip >= 0,
             f"time_limit and grad_clip must be >= 0 (0: off), got {self.time_limit} and {self.grad_clip}"),
            # numpy takes seeds below 2**32, and each process seeds it with seed + its rank
            (0 <= self.seed <= 2**32 - 2**16, f"seed must be in [0, 2**32 - 2**16], got {self.seed}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(message)
        # the multi-scale 3D module's coarsest level, 1/multiple of the crop and of the range: batch norm in
        # training needs two values of each channel there
        m = MSDCNet.multiple
        coarsest = self.batch_size * (self.crop[0] // m) * (self.crop[1] // m) * (self.max_disp // m)
        if self.matching == "multiscale" and coarsest < 2:
            raise ValueError(f"batch_size {self.batch_size} with crop {self.crop} and max_disp {self.max_disp} leaves "
                             f"one value of each channel at the 3D module's coarsest level (1/{m} of each), where "
                             "batch norm needs two; a larger batch_size, crop or max_disp")
        if self.data_device == "cuda" and self.dataset != "synthetic":
            raise ValueError(f"data_device: only the synthetic pairs are rendered on the GPU, not dataset "
                             f"{self.dataset!r}")
        if self.synthetic and self.dataset != "synthetic":
            raise ValueError(f"synthetic: the generator's options need dataset 'synthetic', got {self.dataset!r}")
        self.synthetic_config()  # a wrong generator option fails here, before anything runs

    def synthetic_config(self):
        """The SyntheticConfig that renders this run's training pairs: --synthetic at the crop's size
        and max_disp's range."""
        fields = {f.name: f for f in dataclasses.fields(SyntheticConfig)}
        for key, value in self.synthetic.items():
            if key in ("height", "width", "max_disp"):
                raise ValueError(f"synthetic: {key} is set by --crop and --max-disp, not by --synthetic")
            if key not in fields:
                raise ValueError(f"synthetic: unknown generator option {key!r}; the options are "
                                 f"{', '.join(sorted(set(fields) - {'height', 'width', 'max_disp'}))}")
            try:
                _check_type(fields[key], value)
            except ValueError as error:
                raise ValueError(f"synthetic: {error}") from None
        try:
            return SyntheticConfig(height=self.crop[0], width=self.crop[1], max_disp=self.max_disp,
                                   **{k: tuple(v) if isinstance(v, list) else v for k, v in self.synthetic.items()})
        except ValueError as error:
            raise ValueError(f"synthetic: {error}") from None

    @classmethod
    def from_file(cls, path, **overrides):
        """A YAML (.yaml/.yml) or JSON file of TrainConfig fields, with `overrides` on top."""
        try:
            with open(path, encoding="utf-8") as f:
                text = f.read()
        except OSError as error:
            raise ValueError(f"config file {path!r} cannot be read ({error.strerror})") from None
        except UnicodeDecodeError:
            raise ValueError(f"config file {path!r} is not text; expected YAML or JSON") from None
        if path.endswith((".yaml", ".yml")):
            try:
                import yaml
            except ImportError:
                raise ValueError(f"config file {path!r} is YAML, and PyYAML is not installed: pip install pyyaml "
                                 "(or the [train] extra)") from None
        try:
            values = (yaml.safe_load(text) or {}) if path.endswith((".yaml", ".yml")) else json.loads(text)
        except Exception as error:  # yaml.YAMLError or json.JSONDecodeError
            language = "YAML" if path.endswith((".yaml", ".yml")) else "JSON"
            raise ValueError(f"config file {path!r} is not valid {language} ({str(error).splitlines()[0]})") from None
        if not isinstance(values, dict):
            raise ValueError(f"{path}: expected a mapping of TrainConfig fields")
        unknown = set(values) - {f.name for f in dataclasses.fields(cls)}
        if unknown:
            raise ValueError(f"{path}: unknown TrainConfig fields {sorted(unknown)}")
        if isinstance(values.get("synthetic"), dict) and isinstance(overrides.get("synthetic"), dict):
            # the flag's generator options add to the file's
            overrides = {**overrides, "synthetic": {**values["synthetic"], **overrides["synthetic"]}}
        values.update(overrides)
        return cls(**values)
