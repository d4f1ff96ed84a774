"""The settings of a fine-tuning run (:class:`FinetuneConfig`, the CLI's flags) and their checks."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from snapseg.infra.errors import InputError
from snapseg.infra.settings import from_preset

from .head import WEIGHT_SCHEMES

MODES = ("pretrained", "random", "imagenet", "scratch")


@dataclass
class FinetuneConfig:
    """Training and evaluation settings (defaults are the CLI's)."""

    # "pretrained": the run's mapper, frozen, + head; "random": a mapper of the run's config with every weight fresh,
    # frozen, + head (the control for pretraining); "imagenet": the mapper as pretraining started it (its backbone
    # weights, e.g. ImageNet, the rest fresh from the pretraining seed), frozen, + head (what SNAP adds to ImageNet);
    # "scratch": the pretraining start (backbone weights included) + head trained end to end
    mode: str = "pretrained"
    max_steps: int = 5000  # optimizer steps
    max_minutes: float | None = None  # wall-time cap on training (feature caching and prediction excluded)
    train_fraction: float = 1.0  # share of the labelled train tiles used (deterministic subset)
    batch_size: int = 4  # tiles per step
    lr: float = 1e-3  # Adam learning rate (head, and mapper in scratch mode)
    hidden: int = 64  # channels of the head's 3x3 convs
    # loss weighting from the train labels: sqrt (inverse square-root frequency: the best val mean AP measured,
    # docs/benchmarks.md), paper (official inverse frequency), capped, posweight, focal, none
    class_weights: str = "sqrt"
    flips: bool = True  # random x/y flips of maps and labels at train time
    val_every: int = 250  # steps between validations (best val loss is kept)
    patience: int | None = None  # stop after this many validations without a lower val loss (None: never)
    seed: int = 0  # subset choice, initialisation, sampling, flips
    # seed of the fresh mapper weights in random, imagenet and scratch modes (None: seed; imagenet: the run's seed)
    init_seed: int | None = None
    splits: tuple[str, str, str] = ("train", "val", "test")  # train / val / test split names
    accelerator: str = "auto"  # Lightning accelerator ("auto": a GPU when there is one)
    devices: int = 1  # devices (processes) per node; > 1 trains with DDP, each rank drawing its own batches
    strategy: str = "auto"  # Lightning strategy ("ddp" is chosen for devices > 1)
    workers: int = 0  # DataLoader worker processes for the train/val tiles
    progress: bool = True  # tqdm / Lightning progress bars
    # folder of the frozen backbone units' outputs, one float16 entry per image, shared with other runs (a
    # pretraining run's frozen-cache/, say); None: kept in memory for this run only
    frozen_cache: str | None = None
    # the --preset these settings started from (a label: the values above are what runs)
    preset_name: str | None = None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["splits"] = list(self.splits)
        return d

    @classmethod
    def preset(cls, name: str, **overrides) -> FinetuneConfig:
        """The settings of preset ``name`` (:data:`PRESETS`) with ``overrides``."""
        return from_preset(PRESETS, name, "finetune", **overrides)


# cpu: a 3-minute training budget (at most 1000 steps, validated every 100), the demo's quality on 2 cores;
# paper: the paper's recipe, 5k iterations keeping the checkpoint of lowest validation loss. They differ only
# in RUNTIME_OPTIONS, so a run may resume under the other preset.
PRESETS = {
    "cpu": lambda: FinetuneConfig(max_steps=1000, max_minutes=3.0, val_every=100),
    "paper": lambda: FinetuneConfig(),
}


# options that change how long or where a run trains, not what one step does: they may differ on resume
RUNTIME_OPTIONS = (
    "max_steps",
    "max_minutes",
    "val_every",
    "patience",
    "workers",
    "accelerator",
    "devices",
    "strategy",
    "progress",
    "frozen_cache",
    "preset_name",
)


def check_options(opts: FinetuneConfig) -> None:
    """Refuse an unknown mode, a train fraction outside (0, 1], a batch that does not split over the devices."""
    if opts.mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {opts.mode!r}")
    if opts.class_weights not in WEIGHT_SCHEMES:
        raise InputError("--class-weights", f"must be one of {', '.join(WEIGHT_SCHEMES)}, got {opts.class_weights!r}")
    if not 0 < opts.train_fraction <= 1:
        raise InputError(None, f"--train-fraction must be in (0, 1], got {opts.train_fraction}")
    if opts.devices < 1 or opts.batch_size % opts.devices:
        raise InputError(
            "--batch-size",
            f"the global batch ({opts.batch_size}) must be a multiple of --devices "
            f"({opts.devices}): each device takes an equal share",
        )
