"""`pointocc train`: the paper's recipe, on one process or many (torchrun).

Recipe (docs/model.md, "Training recipe"): AdamW (lr 2e-4, weight decay 0.01 on all parameters),
linear warm-up from 1e-5 over 500 iterations (the paper's 0.59% of its run; scaled to a run's
length when not given), cosine decay to 1e-6, gradient-norm clipping at 35,
mixed precision where the device supports it. Occupancy: CE + Lovasz + sem_scal + geo_scal on the
coarse grid against 2x2x2-reduced labels. Segmentation: Lovasz on point logits + CE on
occupied-voxel logits, with the paper's augmentation.

Batches: every frame runs through the model on its own (the batch-statistics BatchNorms of the
original normalise over one sweep, so stacking frames would change the model); a batch of B frames
is B forward/backward passes whose gradients are averaged before one optimizer step. Under torchrun
each rank takes its share of a global batch of B x world frames and DDP averages the gradients.

Determinism and resume: the data order of epoch e is a permutation seeded by (seed, e), each
frame's augmentation by (seed, e, frame index), and the torch RNG state (drop path) is saved in
every checkpoint, so a run interrupted and resumed reaches the same weights as one that was not.

Weight averaging (`--ema D`, not in the original's recipe): an exponential moving average of
the weights, updated after every optimizer step, is what validation scores and what the
checkpoint's "state_dict" holds (so eval, export and info take it); the optimised weights travel
beside it as "train_state_dict" for resume.
"""

from __future__ import annotations

import copy
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from contextlib import nullcontext
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.distributed as dist
from torch import Tensor, nn

from pointocc_runtime.config import PointOccConfig
from pointocc_runtime.io import write_atomic
from pointocc_runtime.preprocess import occupancy_queries, prepare_points

from .data.augment import (
    augment_occupancy,
    augment_points,
    check_occupancy_symmetric,
    mix_sectors,
)
from .data.sources import Frame
from .evaluate import eval_document, evaluate
from .freeze import freeze, learnable_count, parse_freeze
from .losses import (
    occupancy_loss_terms,
    segmentation_loss_terms,
    training_target,
    voxel_majority_labels,
)
from .metrics import format_table, save_json
from .model import (
    GridSampling,
    PointOcc,
    load_imagenet_swin,
    projector_inputs,
    save_checkpoint,
)
from .model.pointocc import read_payload

#: The paper's run: 24 epochs of the 28,130 nuScenes training samples at a global batch of 8 (one
#: frame on each of 8 GPUs), 3,517 steps per epoch, with 500 warm-up iterations, 0.59% of it.
PAPER_TOTAL_ITERS = 24 * math.ceil(28_130 / 8)
PAPER_WARMUP_ITERS = 500


def scaled_warmup(total: int) -> int:
    """The paper's warm-up share of a run of `total` iterations: 500 for the paper's own length,
    never more than 500, e.g. 12 for a 2,000-iteration run (and 0 under 85)."""
    return min(PAPER_WARMUP_ITERS, round(PAPER_WARMUP_ITERS * total / PAPER_TOTAL_ITERS))


@dataclass(frozen=True)
class TrainSettings:
    """Optimisation settings; defaults are the paper's recipe (the warm-up scaled to the run's
    length when not given: `scaled_warmup`)."""

    iters: int | None = None
    epochs: int | None = None
    batch: int = 1
    lr: float = 2e-4
    weight_decay: float = 0.01
    warmup_iters: int | None = None  # None: `scaled_warmup(total)`
    warmup_start_lr: float = 1e-5
    min_lr: float = 1e-6
    grad_clip: float = 35.0
    seed: int = 0
    amp: bool | None = None  # None: bf16 autocast on CUDA, off on CPU
    augment: bool = True  # segmentation only
    occ_augment: bool = False  # occupancy grid symmetries (not the original's recipe)
    occ_mix: float = 0.0  # occupancy: chance of a sector swap with another scene (not either)
    ema: float = 0.0  # decay of the weights' moving average; 0: none (not in the original)
    freeze: tuple[str, ...] = ()  # Swin block weights kept frozen: "attn", "ffn" (`freeze.py`)
    log_every: int = 10
    checkpoint_every: int = 0  # iterations; 0: at the end of each epoch only

    def total_iters(self, steps_per_epoch: int) -> int:
        if (self.iters is None) == (self.epochs is None):
            raise ValueError("give exactly one of --iters and --epochs")
        return self.iters if self.iters is not None else self.epochs * steps_per_epoch

    def warmup(self, total: int) -> int:
        """Warm-up iterations of a run of `total` (never all of it)."""
        warm = scaled_warmup(total) if self.warmup_iters is None else self.warmup_iters
        return min(warm, max(total - 1, 0))


def learning_rate(step: int, total: int, s: TrainSettings) -> float:
    """Linear warm-up from warmup_start_lr to lr, then cosine to min_lr at `total`."""
    warm = s.warmup(total)
    if step < warm:
        return s.warmup_start_lr + (s.lr - s.warmup_start_lr) * step / warm
    progress = (step - warm) / max(total - warm, 1)
    return s.min_lr + 0.5 * (s.lr - s.min_lr) * (1 + math.cos(math.pi * min(progress, 1.0)))


class WeightAverage:
    """An exponential moving average of a model's weights (parameters and float buffers; the
    integer ones are copied). The decay ramps up as min(decay, (1 + t) / (10 + t)) at update t,
    so the first updates follow the weights closely rather than the random initialisation."""

    def __init__(self, model: nn.Module, decay: float):
        if not 0.0 < decay < 1.0:
            raise ValueError(f"--ema is a decay in (0, 1), e.g. 0.998; got {decay}")
        self.decay = decay
        self.model = copy.deepcopy(model).eval().requires_grad_(False)

    @torch.no_grad()
    def update(self, model: nn.Module, step: int) -> None:
        """Fold in the weights after optimizer step `step` (0-based)."""
        d = min(self.decay, (1 + step) / (10 + step))
        ours = self.model.state_dict()
        for name, value in model.state_dict().items():
            if value.dtype.is_floating_point:
                ours[name].lerp_(value, 1.0 - d)
            else:
                ours[name].copy_(value)


def epoch_order(n: int, seed: int, epoch: int) -> np.ndarray:
    return np.random.default_rng([seed, epoch]).permutation(n)


class LossModel(nn.Module):
    """PointOcc + its training loss in one forward (what DDP wraps)."""

    def __init__(self, model: PointOcc):
        super().__init__()
        self.model = model
        config = model.config
        if config.task == "occ":  # the whole grid in one call: sampled as sparse products
            self.occ_sampling = GridSampling(config, occupancy_queries(config))

    def forward(self, inputs: list[Tensor], queries: Tensor, targets: dict[str, Tensor]):
        """One frame -> (loss, {term: value})."""
        config = self.model.config
        tpv = self.model.encode(*self.model.project(*inputs))
        if config.task == "occ":
            logits = self.model.tpv_aggregator.decode(self.occ_sampling(tpv))  # (Q, C)
            logits = logits.t().reshape(1, config.num_classes, *config.occ_coarse_size)
            terms = occupancy_loss_terms(logits, targets["occupancy"][None])
        else:
            n = targets["point_labels"].shape[0]
            logits = self.model.head(*tpv, torch.cat([queries, targets["voxel_queries"]]))
            terms = segmentation_loss_terms(
                logits[:n], targets["point_labels"], logits[n:], targets["voxel_labels"]
            )
        loss = sum(terms.values())
        return loss, {k: float(v.detach()) for k, v in terms.items()}


def frame_tensors(
    frame: Frame, config: PointOccConfig, rng, augment: bool, device, occ_augment: bool = False
):
    """A frame -> (projector inputs, queries, targets) on the device."""
    points, occupancy = frame.points, frame.occupancy
    if config.task == "seg" and augment:
        points = augment_points(points, rng)
    if config.task == "occ" and occ_augment:
        points, occupancy = augment_occupancy(points, occupancy, rng)
    prepared = prepare_points(points, config)
    inputs = projector_inputs(prepared, device)
    queries = torch.from_numpy(prepared.queries).to(device)
    if config.task == "occ":
        occ = torch.from_numpy(occupancy.astype(np.int64))
        targets = {"occupancy": training_target(occ, config.occ_coarse_ratio).to(device)}
    else:
        labels = torch.from_numpy(frame.point_labels.astype(np.int64))
        voxels, voxel_labels = voxel_majority_labels(torch.from_numpy(prepared.cell), labels)
        targets = {
            "point_labels": labels.to(device),
            "voxel_queries": (voxels.float() + 0.5).to(device),
            "voxel_labels": voxel_labels.to(device),
        }
    return inputs, queries, targets


class Trainer:
    """Single- or multi-process training of one config on one source."""

    def __init__(
        self,
        config: PointOccConfig,
        train_source: Sequence,
        out_dir: str | Path,
        settings: TrainSettings,
        val_source: Sequence | None = None,
        imagenet: str | None = None,
        device: str | None = None,
        log: Callable[[str], None] = print,
    ):
        self.config, self.source, self.val, self.s = config, train_source, val_source, settings
        if settings.occ_augment:
            if config.task != "occ":
                raise ValueError(f"--occ-augment needs an occupancy config, not {config.name}")
            check_occupancy_symmetric(config.occ_size, config.occ_range)
        if settings.occ_mix:
            if config.task != "occ":
                raise ValueError(f"--occ-mix needs an occupancy config, not {config.name}")
            if not 0.0 <= settings.occ_mix <= 1.0:
                raise ValueError(f"--occ-mix is a probability in [0, 1], got {settings.occ_mix}")
            if len(train_source) < 2:
                raise ValueError("--occ-mix swaps sectors between scenes and needs at least 2")
        self.out = Path(out_dir)
        self.rank, self.world = _dist_setup()
        self._log = log if self.rank == 0 else (lambda s: None)
        self._bar_open = False  # a progress bar is on the terminal's current line
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        if self.device.type == "cuda":
            self.device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", 0)))
        torch.manual_seed(settings.seed)
        self.model = PointOcc(config)
        if imagenet:
            kept = load_imagenet_swin(self.model.lidar_backbone, imagenet)
            self.log(f"ImageNet Swin-T weights from {imagenet} ({len(kept)} entries kept fresh)")
        if settings.freeze:
            frozen = freeze(self.model, settings.freeze)
            self.log(
                f"frozen: the Swin blocks' {' and '.join(settings.freeze)} weights ({len(frozen)} "
                f"tensors); {learnable_count(self.model):,} parameters learnable"
            )
        self.model.to(self.device).train()
        self.ema = WeightAverage(self.model, settings.ema) if settings.ema else None
        self.loss_model = LossModel(self.model).to(self.device)
        self.ddp = self.loss_model
        if self.world > 1:
            self.ddp = nn.parallel.DistributedDataParallel(
                self.loss_model, device_ids=[self.device.index] if self.device.index else None
            )
        self.optimizer = torch.optim.AdamW(  # the frozen parameters are not the optimiser's
            [p for p in self.model.parameters() if p.requires_grad],
            lr=settings.lr,
            weight_decay=settings.weight_decay,
        )
        global_batch = settings.batch * self.world
        self.steps_per_epoch = max(1, len(train_source) // global_batch)
        self.total = settings.total_iters(self.steps_per_epoch)
        self.step = 0
        self.amp = settings.amp if settings.amp is not None else self.device.type == "cuda"
        self.history: list[dict[str, Any]] = []

    def log(self, message: str) -> None:
        if self._bar_open:
            print(file=sys.stderr)
            self._bar_open = False
        self._log(message)

    # -- checkpoints ---------------------------------------------------------------------------

    def checkpoint_path(self, name: str = "last.pt") -> Path:
        return self.out / name

    @property
    def shipped(self) -> PointOcc:
        """The weights validation scores and the checkpoint ships: the average, if kept."""
        return self.ema.model if self.ema else self.model

    def save(self, name: str = "last.pt") -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        extra = {"train_state_dict": self.model.state_dict()} if self.ema else {}
        save_checkpoint(
            self.shipped,
            str(self.checkpoint_path(name)),
            optimizer=self.optimizer.state_dict(),
            global_iter=self.step,
            epoch=self.step // self.steps_per_epoch,
            total_iters=self.total,
            settings=json.dumps(asdict(self.s)),
            torch_rng=torch.get_rng_state(),
            **extra,
        )

    def resume(self, path: str | Path) -> None:
        payload = read_payload(path)
        if "optimizer" not in payload or "config" not in payload:
            raise ValueError(f"{path} is not a training checkpoint of pointocc; --resume needs one")
        if PointOccConfig.from_json(payload["config"]) != self.config:
            raise ValueError(f"{path} was trained with another config; resume needs the same one")
        trained = tuple(json.loads(payload.get("settings", "{}")).get("freeze", ()))
        if trained != self.s.freeze:
            raise ValueError(
                f"{path} was trained with --freeze {','.join(trained) or '(none)'}; resume with "
                f"the same, not {','.join(self.s.freeze) or '(none)'}"
            )
        averaged = "train_state_dict" in payload
        if averaged != bool(self.ema):
            kept = "keeps a" if averaged else "keeps no"
            raise ValueError(f"{path} {kept} weight average; resume with the --ema it was "
                             "trained with")  # fmt: skip
        self.model.load_state_dict(payload["train_state_dict" if averaged else "state_dict"])
        if self.ema:
            self.ema.model.load_state_dict(payload["state_dict"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.step = int(payload["global_iter"])
        torch.set_rng_state(payload["torch_rng"])
        if self.rank == 0:  # a run stopped after its last checkpoint logged steps it now repeats
            for name in ("train_log.jsonl", "eval_log.jsonl"):
                _drop_records_after(self.out / name, self.step)
        self.log(f"resumed from {path} at iteration {self.step}/{self.total}")

    # -- the loop ------------------------------------------------------------------------------

    def frames_of_step(self, step: int) -> list[int]:
        epoch, pos = divmod(step, self.steps_per_epoch)
        order = epoch_order(len(self.source), self.s.seed, epoch)
        gb = self.s.batch * self.world
        start = pos * gb + self.rank * self.s.batch
        return [int(order[(start + i) % len(order)]) for i in range(self.s.batch)]

    def train_step(self) -> dict[str, float]:
        epoch = self.step // self.steps_per_epoch
        lr = learning_rate(self.step, self.total, self.s)
        for group in self.optimizer.param_groups:
            group["lr"] = lr
        self.optimizer.zero_grad(set_to_none=True)
        totals: dict[str, float] = {}
        indices = self.frames_of_step(self.step)
        for j, index in enumerate(indices):
            rng = np.random.default_rng([self.s.seed, epoch, index])
            inputs, queries, targets = frame_tensors(
                self.frame(index, rng), self.config, rng, self.s.augment, self.device,
                self.s.occ_augment,
            )  # fmt: skip
            sync = j == len(indices) - 1 or self.world == 1
            context = self.ddp.no_sync() if not sync else nullcontext()
            with context:
                with torch.autocast(self.device.type, torch.bfloat16, enabled=self.amp):
                    loss, terms = self.ddp(inputs, queries, targets)
                (loss / len(indices)).backward()
            for k, v in terms.items():
                totals[k] = totals.get(k, 0.0) + v / len(indices)
        norm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), self.s.grad_clip)
        self.optimizer.step()
        if self.ema:
            self.ema.update(self.model, self.step)
        self.step += 1
        return {"loss": sum(totals.values()), **totals, "lr": lr, "grad_norm": float(norm)}

    def frame(self, index: int, rng: np.random.Generator) -> Frame:
        """Training frame `index`; with occ_mix, by that chance a sector of another frame in
        its place (`mix_sectors`), drawn from the frame's own rng (so a resumed run repeats it)."""
        frame = self.source[index]
        if not self.s.occ_mix or rng.random() >= self.s.occ_mix:
            return frame
        other = int(rng.integers(len(self.source) - 1))
        partner = self.source[other + (other >= index)]  # any frame but this one
        points, occupancy = mix_sectors(
            frame.points, frame.occupancy, partner.points, partner.occupancy, rng,
            self.config.occ_range,
        )  # fmt: skip
        return Frame(f"{frame.name}+{partner.name}", points, None, occupancy)

    def fit(self, stop_after: int | None = None) -> list[dict[str, Any]]:
        """Train to the end (or stop after `stop_after` iterations, checkpointing first)."""
        log_path = self.out / "train_log.jsonl"
        self.out.mkdir(parents=True, exist_ok=True)
        writer = _tensorboard(self.out) if self.rank == 0 else None
        t0, frames = time.perf_counter(), 0
        self.log(
            f"training {self.config.name} for {self.total} iterations "
            f"({self.steps_per_epoch} per epoch, {self.s.batch} x {self.world} frames each)"
        )
        try:
            while self.step < self.total:
                record = self.train_step()
                frames += self.s.batch * self.world
                record = {"iter": self.step, **record}
                rate = frames / (time.perf_counter() - t0)
                line = (
                    f"iter {self.step}/{self.total} loss {record['loss']:.4f} "
                    f"lr {record['lr']:.2e} {rate:.2f} frames/s"
                )
                if self.step % self.s.log_every == 0 or self.step == self.total:
                    self.log(line)
                elif self.rank == 0 and sys.stderr.isatty():
                    print(f"\r{_bar(self.step, self.total)} {line}", end="", file=sys.stderr)
                    self._bar_open = True
                if self.rank == 0:
                    with open(log_path, "a") as fh:
                        fh.write(json.dumps(record) + "\n")
                    if writer:
                        for k, v in record.items():
                            writer.add_scalar(f"train/{k}", v, self.step)
                epoch_end = self.step % self.steps_per_epoch == 0 or self.step == self.total
                if epoch_end:
                    self.end_of_epoch(writer)  # checkpoints too
                elif self.s.checkpoint_every and self.step % self.s.checkpoint_every == 0:
                    self.save()
                if stop_after is not None and self.step >= stop_after:
                    if not epoch_end:
                        self.save()
                    return self.history
        except KeyboardInterrupt:
            self.save()
            self.log(f"interrupted: checkpoint at iteration {self.step} in {self.out}")
            raise
        return self.history  # the last iteration ended an epoch, so it is checkpointed

    def end_of_epoch(self, writer) -> None:
        epoch = math.ceil(self.step / self.steps_per_epoch)
        self.save()
        if self.val is None or self.rank != 0:
            return
        result = evaluate(self.shipped, self.val)
        doc = {"iter": self.step, "epoch": epoch, **eval_document(result, self.config.task)}
        if self.ema:  # the optimised weights too: what the average adds
            raw = eval_document(evaluate(self.model, self.val), self.config.task)
            doc["optimised"] = {k: raw[k] for k in ("miou", "geometry_iou") if k in raw}
        self.model.train()
        self.history.append(doc)
        save_json(result, self.out / f"eval_epoch{epoch:03d}.json")
        with open(self.out / "eval_log.jsonl", "a") as fh:
            fh.write(json.dumps(doc) + "\n")
        if writer:
            writer.add_scalar("val/miou", result["miou"] or 0.0, self.step)
        grid = result.get("training_grid")
        also = f" (training grid {_pct(grid['miou'])})" if grid else ""
        if self.ema:
            also += f" (optimised weights {_pct(doc['optimised']['miou'])})"
        self.log(f"epoch {epoch}: val mIoU {_pct(result['miou'])}{also}")
        self.log(format_table(result))


def _drop_records_after(path: Path, step: int) -> None:
    """Keep the JSON lines of `path` whose "iter" is at most `step` (rewritten atomically), so a
    resumed run's log holds each iteration once. A line cut short by the kill is dropped too."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    kept = [line for line in lines if _logged_iter(line) <= step]
    if len(kept) < len(lines):
        write_atomic(path, lambda tmp: Path(tmp).write_text("".join(kept)))


def _logged_iter(line: str) -> float:
    """The "iter" of one log line; infinity for a line that is not a whole record."""
    try:
        return json.loads(line)["iter"] if line.endswith("\n") else math.inf
    except (ValueError, KeyError, TypeError):
        return math.inf


def _bar(step: int, total: int, width: int = 24) -> str:
    """A text progress bar, e.g. [#########...............]."""
    done = round(width * step / max(total, 1))
    return "[" + "#" * done + "." * (width - done) + "]"


def _pct(v: float | None) -> str:
    return "n/a" if v is None else f"{100 * v:.2f}%"


def _dist_setup() -> tuple[int, int]:
    """(rank, world size) from torchrun's environment; initialises the process group."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world == 1:
        return 0, 1
    if not dist.is_initialized():
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        dist.init_process_group(backend)
    return dist.get_rank(), dist.get_world_size()


def _tensorboard(out: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:  # tensorboard is optional
        return None
    return SummaryWriter(str(out / "tb"))


def main_train(args, log=print) -> int:
    """Entry of `pointocc train` (argparse namespace from the CLI)."""
    from pointocc_runtime.config import get_config

    from .data.sources import open_source

    config = get_config(args.config)
    settings = TrainSettings(
        iters=args.iters, epochs=args.epochs, batch=args.batch, lr=args.lr,
        warmup_iters=args.warmup, seed=args.seed, log_every=args.log_every,
        checkpoint_every=args.checkpoint_every, augment=not args.no_augment,
        occ_augment=args.occ_augment, occ_mix=args.occ_mix, ema=args.ema,
        freeze=parse_freeze(args.freeze),
        amp={"auto": None, "on": True, "off": False}[args.amp],
    )  # fmt: skip
    train_source = open_source(args.data, config, "train")
    val_spec = args.val or (args.data if args.data.startswith("synthetic") else None)
    val_source = open_source(_val_spec(val_spec), config, "val") if val_spec else None
    trainer = Trainer(
        config, train_source, args.out, settings, val_source, imagenet=args.imagenet, log=log
    )
    if args.resume:
        trainer.resume(args.resume)
    trainer.fit()
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


def _val_spec(spec: str) -> str:
    """Default validation set of a synthetic training source: 8 scenes of the val seeds."""
    if spec.startswith("synthetic"):
        _, _, n = spec.partition(":")
        return f"synthetic:{min(int(n) if n else 8, 8)}"
    return spec


__all__ = ["LossModel", "TrainSettings", "Trainer", "WeightAverage", "learning_rate", "main_train"]
