"""Training: streaming shards, KL loss over three heads, Adam, early stopping, resumable.

The paper's optimiser settings are the defaults: Adam, lr 0.001 with decay 0.0002 per step
(``lr / (1 + decay * step)``), mini-batches of 42, early stopping on the validation split.

A run folder holds::

    config.json        the resolved config (defaults < --config file < key=value overrides)
    last.pt            full state (model, optimiser, step, epoch, position, best score): resume
    best.safetensors   the best model by validation score, half precision, with preprocessing
    metrics.jsonl      one line per validation: step, epoch, losses, errors in degrees

Under ``torchrun --nproc-per-node N`` the run is data-parallel (:mod:`.distributed`):
``batch_size`` stays the global batch (each process takes ``batch_size / N`` crops of its own
share of the stream), and only the first process validates and writes the run folder; the
others follow its stop decisions. ``device`` picks a GPU where one exists; ``amp`` turns on
mixed precision (bfloat16 where the device has it, else float16 with loss scaling).
"""

from __future__ import annotations

import json
import math
import signal
import sys
import threading
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch.nn import functional as F

from ..atomic import atomic_path
from ..bins import default_bins
from ..data.build import check_dataset
from ..data.dataset import ShardStream, collate, encode_targets
from ..decode import decode_distributions
from ..jsonl import read_json
from ..model import (
    HEADS,
    CalibrationNet,
    PairedNet,
    check_architecture,
    kl_loss,
    load_checkpoint,
    make_field_head,
    save_checkpoint,
)
from ..preprocess import Preprocess
from .distributed import Processes, join, leave

__all__ = ["TrainConfig", "train", "evaluate_split", "resolve_config"]


@dataclass
class TrainConfig:
    data: str = ""
    out: str = ""
    backbone: str = "efficientnet-lite0"
    head: str = "pool"  # "pool" (the paper's global pooling) or "spatial" (see model.py)
    pretrained: bool = True
    input_size: int = 96
    effective_height: int = 48  # inference preprocessing (training crops carry their own)
    batch_size: int = 42
    lr: float = 1e-3
    lr_decay: float = 2e-4
    backbone_lr_scale: float = 1.0  # < 1 fine-tunes the pretrained backbone more gently
    ema_decay: float = 0.0  # > 0: validate and keep an exponential moving average of weights
    epochs: int = 10
    patience: int = 4  # validations without improvement before stopping
    val_every: int = 0  # steps between validations; 0 = once an epoch
    checkpoint_every: int = 100  # steps
    label_smoothing: float = 1.0  # Gaussian, in bins
    workers: int = 1
    threads: int = 0  # torch threads; 0 = torch's default
    seed: int = 0
    max_minutes: float = 0.0  # stop (resumably) after this long; 0 = no limit
    max_steps: int = 0  # stop after this many steps (equal-step comparisons); 0 = no limit
    init: str = ""  # start from this checkpoint's weights (fine-tuning)
    # > 0: weight each sample's loss by 1 + w * (perceptual sensitivity of its current error) / 100
    perceptual_weight: float = 0.0
    zoom: float = 0.0  # share of training crops replaced by their zoomed-in centre (augment.py)
    # > 0: also regress the perspective field (latitude, up vector) of each of the spatial
    # head's 3x3 cells from that cell's features, this weight times its L1 loss (radians)
    field_weight: float = 0.0
    # comma-separated parameter-name prefixes to train (e.g. "heads.vfov"); the rest stays as
    # ``init`` left it, batch-norm statistics included; empty = train everything
    train_only: str = ""
    # > 0: keep the heads named in distill_heads close to what the ``init`` checkpoint says on
    # each training crop (learning without forgetting): this weight times the KL divergence
    # from its distributions to the model's, beside the loss on the labels
    distill_weight: float = 0.0
    distill_heads: str = "psi,rho"
    # labelled folders of photos (photocal data export; comma-separated) to validate on as the
    # calibrator sees them (area-downsampled to effective_height), instead of the build's
    # validation crops, which each keep the resolution they were cut at
    val_photos: str = ""
    # the parameters whose validation medians, summed, choose best.safetensors ("vfov" for a
    # network read only for its field of view, photocal model pair --vfov)
    score: str = "roll,pitch,vfov"
    device: str = "auto"  # auto (a CUDA GPU where there is one), cpu, cuda or cuda:N
    amp: bool = False  # mixed precision

    @property
    def score_params(self) -> tuple[str, ...]:
        return tuple(k.strip() for k in self.score.split(","))

    def __post_init__(self):
        check_architecture(self.backbone, self.head)
        for key in ("batch_size", "epochs", "input_size", "checkpoint_every"):
            if getattr(self, key) < 1:
                raise ValueError(f"{key} must be at least 1; got {getattr(self, key)}")
        if self.lr <= 0:
            raise ValueError(f"lr must be positive; got {self.lr}")
        if not 0.0 <= self.zoom <= 1.0:
            raise ValueError(f"zoom is a share of the training crops, 0 to 1; got {self.zoom}")
        if self.distill_weight < 0 or (self.distill_weight > 0 and not self.init):
            raise ValueError(
                "distill_weight must be >= 0, and > 0 needs init= (the checkpoint to stay "
                f"close to); got {self.distill_weight}"
            )
        bad = [h for h in self.distill_heads.split(",") if h.strip() not in HEADS]
        if bad:
            raise ValueError(f"distill_heads: unknown head {bad[0]!r} (heads: {', '.join(HEADS)})")
        for i, k in enumerate(self.score_params):
            if k not in ("roll", "pitch", "vfov") or k in self.score_params[:i]:
                raise ValueError(
                    f"score: {'a repeated' if k in self.score_params[:i] else 'unknown'} "
                    f"parameter {k!r} (a comma-separated list of roll, pitch, vfov, each once)"
                )
        if self.field_weight < 0 or (self.field_weight > 0 and self.head != "spatial"):
            raise ValueError(
                "field_weight must be >= 0, and > 0 needs head=spatial (its cells "
                f"are the field's); got {self.field_weight} with head={self.head}"
            )


def _parse_value(item: str, raw: str, kind: str):
    """A ``key=value`` override's value as its config field's type (JSON syntax)."""
    try:
        value = json.loads(raw)
    except json.JSONDecodeError:
        value = None
    ok, wanted = {
        "bool": ((bool,), "true or false"),
        "int": ((int,), "an integer"),
        "float": ((int, float), "a number"),
    }[kind]
    if value is None or not isinstance(value, ok) or (kind != "bool" and isinstance(value, bool)):
        raise ValueError(f"override '{item}': expected {wanted}")
    return float(value) if kind == "float" else value


# What a resumed run may change: how long it goes on, how often it looks, where it runs.
RESUMABLE_KEYS = (
    "out",
    "data",  # the same folder however it is spelt (checked as such)
    "epochs",
    "max_steps",
    "max_minutes",
    "patience",
    "val_every",
    "checkpoint_every",
    "workers",
    "threads",
    "device",
    "amp",
)


def resolve_config(overrides: list[str], config_file: str | None = None, **given) -> TrainConfig:
    """Defaults, then a run folder's own config where ``out`` holds a run (a rerun resumes it
    as it was), then a JSON config file, then keyword arguments, then ``key=value`` strings."""
    values = {}
    if config_file:
        values.update(read_json(config_file, "config file"))
    values.update({k: v for k, v in given.items() if v is not None})
    types = {f.name: f.type for f in fields(TrainConfig)}
    for item in overrides:
        if "=" not in item:
            raise ValueError(f"override '{item}' is not key=value")
        key, raw = item.split("=", 1)
        if key not in types:
            raise ValueError(f"unknown config key '{key}' (known: {', '.join(types)})")
        values[key] = raw if types[key] == "str" else _parse_value(item, raw, types[key])
    unknown = set(values) - set(types)
    if unknown:
        raise ValueError(f"unknown config keys: {', '.join(sorted(unknown))}")
    run_config = Path(values["out"]) / "config.json" if values.get("out") else None
    if run_config is not None and run_config.exists():
        saved = read_json(run_config, "run config")
        values = {**{k: v for k, v in saved.items() if k in types}, **values}
    return TrainConfig(**values)


@torch.no_grad()
def perceptual_weights(logits, labels, bins, strength: float) -> torch.Tensor:
    """``1 + strength * s / 100`` per sample, ``s`` the perceptual sensitivity (percent) of the
    error the network currently makes on it: noticeable errors weigh more."""
    from ..camera import rho_to_pitch
    from ..perceptual import perceptual_sensitivity

    # Expectations only, in torch: the full decoding's Monte Carlo spread is too slow per step,
    # and numpy's BLAS threads would spin against torch's (measured: 1.5 -> 7 s a step).
    est = {
        k: (
            torch.softmax(logits[k].detach().float().cpu(), -1)
            * torch.as_tensor(bins[k].centers, dtype=torch.float32)
        )
        .sum(-1)
        .numpy()
        .astype(float)
        for k in HEADS
    }
    est_pitch = rho_to_pitch(est["rho"], est["vfov"])
    truth = np.degrees([[x[k] for x in labels] for k in ("vfov", "pitch", "roll")])
    guess = np.degrees([est["vfov"], est_pitch, est["psi"]])
    s = perceptual_sensitivity(truth, np.clip(guess, [[1], [-89], [-180]], [[179], [89], [180]]))
    return torch.as_tensor(1.0 + strength * np.atleast_1d(s) / 100.0, dtype=torch.float32)


def field_loss(pred: torch.Tensor, labels: list[dict]) -> torch.Tensor:
    """Mean L1 between predicted and true perspective fields, ``(B, 3, 3, 3)`` each."""
    target = torch.from_numpy(np.stack([x["field"] for x in labels])).to(pred.device)
    return (pred.float() - target).abs().mean()


def _lr_lambda(decay: float):
    return lambda step: 1.0 / (1.0 + decay * step)


@torch.no_grad()
def split_errors(model: CalibrationNet, loader, bins) -> tuple[dict[str, np.ndarray], float]:
    """Per-sample absolute errors in degrees (roll, pitch, vfov) and the summed KL loss."""
    model.eval()
    device = next(model.parameters()).device
    loss_sum, errs = 0.0, {"roll": [], "pitch": [], "vfov": []}
    for images, labels in loader:
        logits = {k: v.float().cpu() for k, v in model(images.to(device)).items()}
        loss, _ = kl_loss(logits, encode_targets(labels, bins, 0.0))
        loss_sum += float(loss) * len(labels)
        probs = {k: torch.softmax(logits[k], -1).numpy() for k in HEADS}
        est = decode_distributions(probs, bins)
        for key in errs:
            truth = np.array([x[key] for x in labels])
            errs[key].append(np.degrees(np.abs(est[key] - truth)))
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in errs.items()}, loss_sum


def photo_batches(folder: str | Path, pre: Preprocess, rho_limit: float, batch: int = 64):
    """A labelled photo folder as validation batches ``(images, labels)``, each photo made the
    network's input as :class:`~photocal.calibrator.Calibrator` makes it (labels in radians,
    as the build's shards hold them)."""
    from ..camera import pitch_to_rho
    from ..data.labels import load_labels
    from ..imageio import read_rgb

    labels = load_labels(folder)
    if not labels:
        raise ValueError(f"{folder}: no labelled photos to validate on")
    out = []
    for i in range(0, len(labels), batch):
        chunk = labels[i : i + batch]
        images = np.stack([pre(read_rgb(Path(folder) / x["file"])) for x in chunk])
        rows = []
        for x in chunk:
            roll, pitch, vfov = (math.radians(x[f"{k}_deg"]) for k in ("roll", "pitch", "vfov"))
            rho = float(pitch_to_rho(pitch, vfov))
            rows.append({"roll": roll, "pitch": pitch, "vfov": vfov, "rho": rho,
                         "rho_clipped": float(np.clip(rho, -rho_limit, rho_limit))})  # fmt: skip
        out.append((torch.from_numpy(images), rows))
    return out


def validation_metrics(
    errs: dict[str, np.ndarray], loss_sum: float, score: tuple[str, ...] = ("roll", "pitch", "vfov")
) -> dict:
    """Loss, medians and means in degrees, and the validation score (the sum of the medians of
    the parameters ``score``)."""
    n = len(errs["roll"])
    out = {"loss": loss_sum / max(n, 1), "n": n}
    for key, e in errs.items():
        out[f"{key}_median_deg"] = float(np.median(e))
        out[f"{key}_mean_deg"] = float(np.mean(e))
    out["score"] = sum(out[f"{k}_median_deg"] for k in score)
    return out


def evaluate_split(
    model: CalibrationNet, loader, bins, score: tuple[str, ...] = ("roll", "pitch", "vfov")
) -> dict:
    """Loss and errors in degrees over a loader of ``(images, labels)``."""
    return validation_metrics(*split_errors(model, loader, bins), score=score)


def distill_loss(logits: dict, teacher: torch.nn.Module, images, heads: str) -> torch.Tensor:
    """Sum over ``heads`` (comma-separated) of KL(teacher || model) on the same images,
    averaged over the batch; the teacher sees them without gradients."""
    with torch.no_grad():
        target = teacher(images)
    return sum(
        F.kl_div(
            F.log_softmax(logits[h], -1), F.softmax(target[h].float(), -1), reduction="batchmean"
        )
        for h in (h.strip() for h in heads.split(","))
    )


def _freeze_all_but(model: torch.nn.Module, train_only: str) -> tuple[str, ...]:
    """Freeze every parameter not under one of ``train_only``'s comma-separated prefixes;
    returns the prefixes (empty: nothing frozen). A prefix that names nothing is an error."""
    prefixes = tuple(p.strip() for p in train_only.split(",") if p.strip())
    if not prefixes:
        return ()
    names = [n for n, _ in model.named_parameters()]
    for prefix in prefixes:
        if not any(n.startswith(prefix) for n in names):
            raise ValueError(f"train_only: {prefix!r} names no parameter of the model")
    for name, param in model.named_parameters():
        param.requires_grad_(name.startswith(prefixes))
    return prefixes


def _train_mode(model: torch.nn.Module, prefixes: tuple[str, ...]) -> None:
    """Training mode, except for frozen parts: their batch norm keeps its statistics."""
    model.train()
    if prefixes:
        for name, module in model.named_modules():
            if (
                name
                and not name.startswith(prefixes)
                and not any(p.requires_grad for p in module.parameters(recurse=False))
            ):
                module.training = False  # this module only: a trained child keeps training


def _run_folders(cfg: TrainConfig, write: bool = True) -> tuple[Path, Path]:
    """The dataset and run folders, checked; the run's config written unless ``write`` is
    false (a run folder holding another architecture or dataset is refused)."""
    if not cfg.data or not cfg.out:
        raise ValueError("training needs a dataset folder (--data) and a run folder (--out)")
    data, out = Path(cfg.data), Path(cfg.out)
    if not (data / "config.json").exists():
        raise ValueError(
            f"{data}: not a photocal dataset (no config.json; run 'photocal data build' first)"
        )
    # a shard cut short would only show as fewer crops, a junk one at the first validation
    check_dataset(data, ("train",) if cfg.val_photos else ("train", "val"))
    if write:
        out.mkdir(parents=True, exist_ok=True)
    cfg_path = out / "config.json"
    if cfg_path.exists():
        saved = read_json(cfg_path, "run config")
        # a run goes on as it began (its optimiser, schedule and data order are in last.pt);
        # the best checkpoint's score is kept in the run: another sum would compare unlike numbers
        now = asdict(cfg)
        changed = {k for k in now if k not in RESUMABLE_KEYS and k in saved and saved[k] != now[k]}
        # the same folder however it is spelt (kept absolute since; relative: from here)
        if not saved.get("data") or Path(saved["data"]).resolve() != data.resolve():
            changed.add("data")
        if changed:
            raise ValueError(
                f"{out}: holds a run with other {', '.join(sorted(changed))}; "
                "choose a new --out folder (a rerun without them resumes it)"
            )
    if write:
        kept = {**asdict(cfg), "data": str(data.resolve())}
        cfg_path.write_text(json.dumps(kept, indent=1) + "\n")
    return data, out


def _starting_model(cfg: TrainConfig):
    """The model to train (ImageNet, random or ``init``'s weights) and, with distillation, its
    teacher (``init``'s model, in eval mode)."""
    model = CalibrationNet(cfg.backbone, pretrained=cfg.pretrained and not cfg.init, head=cfg.head)
    if not cfg.init:
        return model, None
    start = load_checkpoint(cfg.init)[0]
    if isinstance(start, PairedNet):
        raise ValueError(
            f"{cfg.init}: a paired checkpoint holds two networks; start a run from one of them "
            "(its info names both)"
        )
    if start.head_type != cfg.head or start.backbone_name != cfg.backbone:
        raise ValueError(
            f"{cfg.init}: a {start.backbone_name}/{start.head_type} checkpoint "
            f"cannot start a {cfg.backbone}/{cfg.head} run"
        )
    model.load_state_dict(start.state_dict())
    return model, start if cfg.distill_weight > 0 else None


def _optimizer(model, field_head, cfg: TrainConfig) -> torch.optim.Optimizer:
    """Adam over the trainable parameters, the backbone's at ``backbone_lr_scale`` times lr."""
    head_params = [
        p for n, p in model.named_parameters() if not n.startswith("backbone.") and p.requires_grad
    ]
    if field_head is not None:
        head_params += list(field_head.parameters())
    return torch.optim.Adam(
        [
            {
                "params": [p for p in model.backbone.parameters() if p.requires_grad],
                "lr": cfg.lr * cfg.backbone_lr_scale,
            },
            {"params": head_params, "lr": cfg.lr},
        ]
    )


class _Trainee(torch.nn.Module):
    """What a training step runs forward: the network's logits and, when the perspective
    field is trained, the field head's prediction from the same features (one module, so
    that DistributedDataParallel averages both's gradients)."""

    def __init__(self, model: CalibrationNet, field_head: torch.nn.Module | None):
        super().__init__()
        self.model, self.field_head = model, field_head

    def forward(self, images):
        features = self.model.feature_map(images)
        field = self.field_head(features) if self.field_head is not None else None
        return self.model.heads_from(features), field


def _step_loss(trainee, teacher, images, labels, bins, cfg: TrainConfig, state: dict):
    """One batch's training loss: the KL to the labels' distributions (perceptually weighted if
    asked), plus distillation and the perspective field where configured; their running means
    go into ``state``."""
    logits, field_pred = trainee(images)
    device = images.device
    weights = (
        perceptual_weights(logits, labels, bins, cfg.perceptual_weight).to(device)
        if cfg.perceptual_weight > 0
        else None
    )
    targets = encode_targets(labels, bins, cfg.label_smoothing)
    logits = {k: v.float() for k, v in logits.items()}
    loss, _ = kl_loss(logits, {k: v.to(device) for k, v in targets.items()}, weights)
    extras = []
    if teacher is not None:
        extras.append(
            (
                "distill_loss",
                cfg.distill_weight,
                distill_loss(logits, teacher, images, cfg.distill_heads),
            )
        )
    if field_pred is not None:
        extras.append(("field_loss", cfg.field_weight, field_loss(field_pred, labels)))
    for key, weight, extra in extras:
        loss = loss + weight * extra
        now = extra.item()
        state[key] = 0.98 * state.get(key, now) + 0.02 * now
    return loss


@dataclass
class _Run:
    """A run's moving parts and its state on disk: ``last.pt`` (resumable) and, at each
    validation that improves, ``best.safetensors`` and a line of ``metrics.jsonl``."""

    out: Path
    model: torch.nn.Module
    opt: torch.optim.Optimizer
    sched: object
    ema: object | None
    field_head: torch.nn.Module | None
    state: dict = field(
        default_factory=lambda: {
            "step": 0,
            "epoch": 0,
            "seen_in_epoch": 0,
            "best": math.inf,
            "best_metrics": None,
            "bad_validations": 0,
            "seconds": 0.0,
        }
    )
    last_metrics: dict | None = None

    def resume(self, announce: bool = True) -> dict:
        """Load ``last.pt`` if the run folder holds one; returns the run's state."""
        last = self.out / "last.pt"
        if last.exists():
            try:
                ck = torch.load(last, map_location="cpu", weights_only=False)
            except Exception as exc:  # noqa: BLE001 - pickle's and zip's errors alike: one line
                raise ValueError(
                    f"{last}: not a readable training state ({type(exc).__name__}); delete it "
                    "to start the run afresh, or choose a new --out folder"
                ) from None
            self.model.load_state_dict(ck["model"])
            self.opt.load_state_dict(ck["optimizer"])
            self.sched.load_state_dict(ck["scheduler"])
            if self.ema is not None and "ema" in ck:
                self.ema.load_state_dict(ck["ema"])
            if self.field_head is not None:
                self.field_head.load_state_dict(ck["field_head"])
            self.state = ck["state"]
            if "torch_rng" in ck:  # dropout and the like draw on where they left off
                torch.set_rng_state(ck["torch_rng"])
            s = self.state
            if announce:
                print(
                    f"resuming {self.out} at step {s['step']} (epoch {s['epoch']})",
                    file=sys.stderr,
                )
        return self.state

    def save_last(self) -> None:
        extra = {"ema": self.ema.state_dict()} if self.ema is not None else {}
        if self.field_head is not None:
            extra["field_head"] = self.field_head.state_dict()
        state = {
            "model": self.model.state_dict(),
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "state": self.state,
            "torch_rng": torch.get_rng_state(),
            **extra,
        }
        with atomic_path(self.out / "last.pt") as partial:
            torch.save(state, partial)

    def validate(self, loader, bins, pre, cfg: TrainConfig, train_mean_camera) -> bool:
        """Score the saved weights (the EMA's, if any) on validation; keep them if better."""
        state = self.state
        judged = self.ema.module if self.ema is not None else self.model
        metrics = evaluate_split(judged, loader, bins, cfg.score_params)
        metrics.update(
            step=state["step"],
            epoch=state["epoch"],
            lr=self.sched.get_last_lr()[-1],
            train_minutes=round(state["seconds"] / 60, 2),
        )
        if "field_loss" in state:  # running mean over recent training steps (radians)
            metrics["train_field_l1"] = state["field_loss"]
        improved = metrics["score"] < state["best"]
        if improved:
            state["best"], state["best_metrics"], state["bad_validations"] = (
                metrics["score"],
                metrics,
                0,
            )
            info = {
                "train_config": asdict(cfg),
                "validation": metrics,
                "train_mean_camera": train_mean_camera,
            }
            save_checkpoint(self.out / "best.safetensors", judged, bins, pre, info=info)
        else:
            state["bad_validations"] += 1
        with open(self.out / "metrics.jsonl", "a") as f:
            f.write(json.dumps(metrics) + "\n")
        self.last_metrics = metrics
        return improved


def train(cfg: TrainConfig, progress: bool = True) -> dict:
    """Train (or resume) a run; returns the best validation metrics (on the main process; the
    others of a distributed run return an empty dict)."""
    procs = join(cfg.device)
    try:
        return _train(cfg, procs, progress)
    finally:
        leave(procs)


def _train(cfg: TrainConfig, procs: Processes, progress: bool) -> dict:
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    if cfg.batch_size % procs.world:
        raise ValueError(
            f"batch_size {cfg.batch_size} (the global batch) does not split evenly over "
            f"{procs.world} processes"
        )
    if procs.main:
        data, out = _run_folders(cfg)
        procs.barrier()
    else:  # the main process checks and writes the run folder first
        procs.barrier()
        data, out = _run_folders(cfg, write=False)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    device = procs.device

    bins = default_bins()
    pre = Preprocess(input_size=cfg.input_size, effective_height=cfg.effective_height)
    model, teacher = _starting_model(cfg)
    # the field's 1x1 convolution is a training aid: kept in last.pt, not in best.safetensors
    field_head = make_field_head() if cfg.field_weight > 0 else None
    trainee = _Trainee(model, field_head).to(device)
    if teacher is not None:
        teacher.to(device)
    prefixes = _freeze_all_but(model, cfg.train_only)
    opt = _optimizer(model, field_head, cfg)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.lr_decay))
    ema = None
    if cfg.ema_decay > 0:
        from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

        ema = AveragedModel(
            model, multi_avg_fn=get_ema_multi_avg_fn(cfg.ema_decay), use_buffers=True
        )
    run = _Run(out, model, opt, sched, ema, field_head)
    state = run.resume(announce=procs.main)
    stepper = procs.wrap(trainee)  # after resuming: every process starts from rank 0's weights
    amp_dtype = (
        torch.bfloat16 if device.type == "cpu" or torch.cuda.is_bf16_supported() else torch.float16
    )
    scaler = torch.amp.GradScaler(device.type, enabled=cfg.amp and amp_dtype == torch.float16)

    train_ds = ShardStream(
        data,
        "train",
        pre,
        augment=True,
        shuffle=True,
        seed=cfg.seed,
        zoom=cfg.zoom,
        field=field_head is not None,
    )
    train_ds.rank, train_ds.world = procs.rank, procs.world
    if cfg.val_photos:
        rho_limit = json.loads((data / "config.json").read_text())["build"]["rho_limit"]
        folders = [f.strip() for f in cfg.val_photos.split(",") if f.strip()] if procs.main else []
        val_loader = [b for f in folders for b in photo_batches(f, pre, rho_limit)]
    else:
        val_ds = ShardStream(data, "val", pre, augment=False, shuffle=False)
        val_loader = DataLoader(val_ds, batch_size=64, collate_fn=collate, num_workers=0)
    summary = json.loads((data / "summary.json").read_text())
    n_train = summary["splits"]["train"]["crops"]
    steps_per_epoch = math.ceil(n_train / cfg.batch_size)
    val_every = cfg.val_every or steps_per_epoch

    def save_last():
        procs.check_same(trainee)
        if procs.main:
            run.save_last()

    def validate():
        """The main process validates; every process learns whether patience ran out."""
        if procs.main:
            improved = run.validate(val_loader, bins, pre, cfg, summary.get("train_mean_camera"))
            metrics = run.last_metrics
            print(
                f"step {state['step']} epoch {state['epoch']}: val roll "
                f"{metrics['roll_median_deg']:.2f} pitch {metrics['pitch_median_deg']:.2f} vfov "
                f"{metrics['vfov_median_deg']:.2f} deg (median){' *' if improved else ''}",
                file=sys.stderr,
            )
            _train_mode(model, prefixes)
        return procs.main_says(state["bad_validations"] >= cfg.patience)

    # Ctrl-C ends the run at the end of its step, saved (a second one stops at once).
    interrupted = []

    def on_interrupt(signum, frame):
        if interrupted:
            raise KeyboardInterrupt
        interrupted.append(True)

    # (not where Ctrl-C is ignored, as in a background job, nor off the main thread); SIGTERM,
    # what schedulers and `docker stop` send, ends the run the same way
    main_thread = threading.current_thread() is threading.main_thread()
    ignored = main_thread and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    handled = ([] if ignored else [signal.SIGINT]) + [signal.SIGTERM] if main_thread else []
    previous = {sig: signal.signal(sig, on_interrupt) for sig in handled}
    try:
        t_start = time.perf_counter()
        seconds_at_start = state["seconds"]
        stop = False
        while state["epoch"] < cfg.epochs and not stop:
            if cfg.max_steps and state["step"] >= cfg.max_steps:
                break
            if procs.main_says(state["bad_validations"] >= cfg.patience):
                if procs.main:
                    print(
                        f"early stop: {cfg.patience} validations without improvement",
                        file=sys.stderr,
                    )
                break
            train_ds.epoch, train_ds.skip = state["epoch"], state["seen_in_epoch"]
            loader = DataLoader(
                train_ds,
                batch_size=cfg.batch_size // procs.world,
                collate_fn=collate,
                num_workers=cfg.workers,
                persistent_workers=False,
                pin_memory=device.type == "cuda",
                # its workers' seeds from a generator of its own: starting an epoch's loader
                # leaves the global one (dropout's) as it was, resumed or not
                generator=torch.Generator().manual_seed(cfg.seed * 1000 + state["epoch"]),
            )
            stepper.train()
            _train_mode(model, prefixes)
            bar = tqdm(
                total=steps_per_epoch,
                initial=state["seen_in_epoch"] // cfg.batch_size,
                desc=f"epoch {state['epoch'] + 1}/{cfg.epochs}",
                unit="step",
                disable=not (progress and procs.main),
                file=sys.stderr,
            )
            batches = iter(loader)
            while True:
                try:
                    batch = next(batches, None)
                except Exception:  # a loader worker that Ctrl-C reached first
                    if not interrupted:
                        raise
                    batch = None
                # the epoch ends when any process's share does, and the run when any was
                # interrupted: one exchange a step, a second only then to tell which
                if procs.any(batch is None or bool(interrupted)):
                    if not procs.any(bool(interrupted)):
                        break
                    save_last()
                    bar.close()
                    if procs.main:
                        print(f"interrupted at step {state['step']}, saved: rerun to resume",
                              file=sys.stderr)  # fmt: skip
                    raise KeyboardInterrupt
                images, labels = batch
                images = images.to(device, non_blocking=True)
                with torch.autocast(device.type, dtype=amp_dtype, enabled=cfg.amp):
                    loss = _step_loss(stepper, teacher, images, labels, bins, cfg, state)
                opt.zero_grad(set_to_none=True)
                scaler.scale(loss).backward()
                scaler.step(opt)
                scaler.update()
                sched.step()
                if ema is not None:
                    ema.update_parameters(model)
                state["step"] += 1
                state["seen_in_epoch"] += len(labels) * procs.world
                state["seconds"] = seconds_at_start + time.perf_counter() - t_start
                bar.update(1)
                bar.set_postfix(
                    loss=f"{loss.item():.3f}",
                    **({"field": f"{state['field_loss']:.3f}"} if "field_loss" in state else {}),
                )
                if state["step"] % val_every == 0 and validate():
                    stop = True
                if cfg.max_steps and state["step"] >= cfg.max_steps:
                    stop = True
                if state["step"] % cfg.checkpoint_every == 0 or stop:
                    save_last()
                if cfg.max_minutes and procs.main_says(
                    (time.perf_counter() - t_start) / 60 > cfg.max_minutes
                ):
                    if procs.main:
                        print(
                            f"time budget of {cfg.max_minutes} min reached; rerun to resume",
                            file=sys.stderr,
                        )
                    save_last()
                    bar.close()
                    return state["best_metrics"] or {}
                if stop:
                    break
            bar.close()
            if not stop:
                if state["step"] % val_every != 0:
                    validate()  # its stop decision is taken at the top of the loop
                state["epoch"] += 1
                state["seen_in_epoch"] = 0
                save_last()
        return (state["best_metrics"] or {}) if procs.main else {}
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
