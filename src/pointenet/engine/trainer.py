"""The training loop: optimiser and schedule from the config, per-epoch validation, checkpoints,
``log.csv``, ``metrics.json``, resume, seeding and progress bars."""

from __future__ import annotations

import csv
import json
import math
import random
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..data.build import build_split, data_options, points_per_cloud
from ..models import create_model
from ..nn.fused import sync_batchnorm
from ..tasks import task_for
from .checkpoint import error_detail, load_checkpoint, model_from_checkpoint, require, save_checkpoint
from .distributed import (all_reduce_sum, barrier, broadcast_from_main, init_distributed,
                          shard_rows)
from .runtime import select_device
from .sections import TrainSection, check_config

# build_split / data_options (pointenet.data.build) and select_device (pointenet.engine.runtime)
# are also importable from here, where they were first defined.
__all__ = ["Trainer", "seed_everything", "make_optimizer", "make_scheduler", "warmup_cosine", "existing_run", "clear_run",
           "RUN_FILES", "build_split", "data_options", "select_device"]

#: What :meth:`Trainer.fit` writes into its folder: a folder holding any of these holds a run.
RUN_FILES = ("config.yaml", "last.pt", "best.pt", "log.csv", "metrics.json", "curves.png")


def existing_run(out: str | Path) -> list[str]:
    """The run files (:data:`RUN_FILES`) already in ``out``; empty when it holds no run."""
    return [name for name in RUN_FILES if (Path(out) / name).exists()]


def clear_run(out: str | Path) -> None:
    """Delete the run files of ``out`` (nothing else in it)."""
    for name in RUN_FILES:
        (Path(out) / name).unlink(missing_ok=True)


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, NumPy and torch; return a torch generator for augmentation and shuffling."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def _section(cfg: TrainSection | dict[str, Any]) -> TrainSection:
    return cfg if isinstance(cfg, TrainSection) else TrainSection.from_dict(cfg)


def make_optimizer(params, cfg: TrainSection | dict[str, Any]) -> torch.optim.Optimizer:
    """The optimiser of a ``train`` section (``optimizer``, ``lr``, ``weight_decay``, ``momentum``)."""
    t = _section(cfg)
    t.require("lr")
    name = t.optimizer.lower()
    if name == "sgd":
        return torch.optim.SGD(params, lr=t.lr, momentum=t.momentum, weight_decay=t.weight_decay)
    if name == "adam":
        return torch.optim.Adam(params, lr=t.lr, weight_decay=t.weight_decay)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=t.lr, weight_decay=t.weight_decay)
    raise ValueError(f"unknown optimizer {name!r}; choose sgd, adam or adamw")


def make_scheduler(opt: torch.optim.Optimizer, cfg: TrainSection | dict[str, Any], steps_per_epoch: int = 1):
    """The learning-rate schedule of a ``train`` section (``scheduler``, ``epochs``, ``min_lr``,
    ``step_size``, ``gamma``, ``warmup_epochs``, ``schedule_per``).

    Stepped once per epoch (``schedule_per: epoch``) or once per training step (``step``; then
    ``steps_per_epoch`` sets the length). With ``warmup_epochs > 0`` or per step, the cosine is
    :func:`warmup_cosine`."""
    t = _section(cfg)
    t.require("epochs")
    if t.schedule_per not in ("epoch", "step"):
        raise ValueError(f"train.schedule_per={t.schedule_per!r}; choose epoch or step")
    per_step = t.schedule_per == "step"
    if t.scheduler == "cosine" and (per_step or t.warmup_epochs > 0):
        unit = steps_per_epoch if per_step else 1
        total, warmup = t.epochs * unit, round(t.warmup_epochs * unit)
        lr = opt.param_groups[0]["lr"]
        return torch.optim.lr_scheduler.LambdaLR(
            opt, lambda i: warmup_cosine(i, total, warmup, lr, t.min_lr) / lr)
    if per_step:
        raise ValueError("train.schedule_per=step needs train.scheduler=cosine")
    if t.scheduler == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=t.epochs, eta_min=t.min_lr)
    if t.scheduler == "step":
        return torch.optim.lr_scheduler.StepLR(opt, step_size=t.step_size, gamma=t.gamma)
    raise ValueError(f"unknown scheduler {t.scheduler!r}; choose cosine or step")


def warmup_cosine(i: int, total: int, warmup: int, lr: float, min_lr: float) -> float:
    """Learning rate at step ``i`` of ``total``: a linear rise over the first ``warmup`` steps to
    ``lr`` (``lr (i + 1) / warmup``), then a cosine from ``lr`` to ``min_lr`` over the rest."""
    if i < warmup:
        return lr * (i + 1) / warmup
    progress = min(1.0, (i - warmup) / max(1, total - warmup))
    return min_lr + (lr - min_lr) * 0.5 * (1 + math.cos(math.pi * progress))


AMP_DTYPES = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def _loader(ds, batch_size: int, shuffle: bool, generator=None, collate=None) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, drop_last=shuffle, generator=generator,
                      collate_fn=collate)


def run_metrics(cfg: dict[str, Any], best: torch.nn.Module, best_row: dict[str, Any], epochs: int,
                eval_options: dict[str, Any]) -> dict[str, Any]:
    """What a run's ``metrics.json`` holds: the task, the best epoch and its validation figures
    (``best_row``, a ``log.csv`` row with ``epoch``), the epochs trained, the trainable parameters
    of ``best`` (the model of ``best.pt``) and, when the data set has a test split, its figures
    (``test_<metric>`` for every metric the task logs), evaluated with ``eval_options``."""
    task_name, task = task_for(cfg["model"]["name"])
    metrics = {"task": task_name, "best_epoch": best_row["epoch"], "epochs": epochs,
               **{k: v for k, v in best_row.items() if k != "epoch"},
               "params": sum(p.numel() for p in best.parameters() if p.requires_grad)}
    try:
        test = build_split(cfg, "test")
    except ValueError:
        test = None
    if test is not None:
        loader = _loader(test, _section(cfg["train"]).batch_size, False,
                         collate=getattr(task, "collate", None))
        res = task.evaluate(best, loader, test, **eval_options)
        metrics.update({f"test_{m}": res[m] for m in task.LOG_METRICS})
    return metrics


def eval_options(t: TrainSection, final: bool = False) -> dict[str, Any]:
    """The evaluation options of a run's validation passes (``final``: of its test-split score,
    with the configured votes)."""
    opts = {"protocol": t.miou_protocol, "seed": t.seed}
    if final:
        opts["voting"] = t.voting
    return opts


def log_fields(task) -> list[str]:
    """The columns of a run's ``log.csv`` for ``task`` (a module of :mod:`pointenet.tasks`)."""
    return ["epoch", "lr", "train_loss", "train_acc"] + [f"val_{m}" for m in task.LOG_METRICS] + ["seconds"]


def write_log(path: str | Path, fields: list[str], history: list[dict[str, Any]]) -> None:
    """``log.csv``: a header of ``fields``, then one row per epoch of ``history``."""
    with Path(path).open("w", newline="") as fh:
        writer = csv.writer(fh)
        writer.writerow(fields)
        writer.writerows([row[k] for k in fields] for row in history)


class Trainer:
    """Trains a model as the config says (the task follows from the model: classification, part
    segmentation or detection) and writes ``out/{config.yaml, last.pt, best.pt, log.csv, metrics.json}``.

    The config is checked first (an unknown key is a ``ValueError``); its ``train`` section is
    read as a :class:`~pointenet.engine.sections.TrainSection` (``self.train``).

    Under ``torchrun`` it trains data-parallel (see :mod:`pointenet.engine.distributed`); on CUDA
    ``train.amp: bf16 | fp16`` turns on mixed precision (ignored on CPU).
    """

    def __init__(self, cfg: dict[str, Any], out: str | Path, progress: bool = True):
        self.cfg, self.out = cfg, Path(out)
        check_config(cfg)
        cfg.setdefault("train", {}).setdefault("seed", 0)
        cfg.setdefault("data", {})
        self.train = t = TrainSection.from_dict(cfg["train"])
        self.device = select_device(t.device)
        self.dist = init_distributed(self.device)
        if self.device.type == "cuda" and self.dist.enabled:
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        self.progress = progress and self.dist.is_main
        self.task_name, self.task = task_for(cfg["model"]["name"])
        self.collate = getattr(self.task, "collate", None)  # variable-size batches (detection)
        self.generator = seed_everything(t.seed)
        self.train_set, self.val_set = build_split(cfg, "train"), build_split(cfg, "val")
        spec = dict(cfg["model"], **self.task.model_args(self.train_set), num_points=points_per_cloud(cfg))
        cfg["model"] = spec
        self.model = create_model(**spec).to(self.device)
        self.training_free = not any(p.requires_grad for p in self.model.parameters())
        self.opt = self.sched = None
        if self.training_free:  # Point-NN: one pass over the training set fills its memory
            cfg["train"]["epochs"] = t.epochs = 1
        else:
            self.opt = make_optimizer(self.model.parameters(), t)
            self.sched = make_scheduler(self.opt, t, max(1, len(self.train_set) // t.batch_size))
        t.require("batch_size")
        self.rows = shard_rows(t.batch_size, self.dist) if self.dist.enabled else slice(None)
        self.net = self._parallel(t.sync_bn)
        self.amp = AMP_DTYPES[t.amp] if self.device.type == "cuda" else None
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp is torch.float16)
        self.key = f"val_{self.task.PRIMARY}"
        self.log_fields = log_fields(self.task)
        self.epoch, self.best, self.history = 0, {self.key: -1.0, "epoch": 0}, []

    def _parallel(self, sync_bn: bool) -> torch.nn.Module:
        """The module the training step calls: ``self.model``, or its DDP wrapper under torchrun."""
        if not self.dist.enabled or self.training_free:
            return self.model
        sync_batchnorm(self.model, sync_bn)
        ids = [self.device.index] if self.device.type == "cuda" else None
        # The presets allocate surface branches they never use (keep_unused, as released).
        unused = self.train.find_unused_parameters
        unused = bool(self.cfg["model"].get("keep_unused", False) if unused is None else unused)
        return torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids, find_unused_parameters=unused)

    def state(self) -> dict[str, Any]:
        return {"task": self.task_name, "model_config": self.cfg["model"], "config": self.cfg,
                **self.task.dataset_info(self.train_set), "model": self.model.state_dict(),
                "optimizer": self.opt.state_dict() if self.opt else None,
                "scheduler": self.sched.state_dict() if self.sched else None,
                "epoch": self.epoch, "best": self.best, "history": self.history,
                "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state()}}

    def resume(self, path: str | Path) -> None:
        """Continue from a checkpoint of this run (``last.pt``): weights, optimiser, schedule,
        epoch, best score, history and random states; ``ValueError`` naming the file and what
        is missing or does not fit."""
        ckpt = load_checkpoint(path)
        require(ckpt, path, "model_config", "model", "epoch", "best", "rng",
                *(("optimizer", "scheduler") if self.opt is not None else ()))
        if ckpt["model_config"] != self.cfg["model"]:
            raise ValueError(f"cannot resume from {path}: it was trained with a different model config")
        try:
            self.model.load_state_dict(ckpt["model"])
            if self.opt is not None:
                self.opt.load_state_dict(ckpt["optimizer"])
                self.sched.load_state_dict(ckpt["scheduler"])
            self.epoch, self.best = int(ckpt["epoch"]), dict(ckpt["best"])
            self.history = list(ckpt.get("history", []))
            torch.set_rng_state(ckpt["rng"]["torch"])
            self.generator.set_state(ckpt["rng"]["generator"])
        except (RuntimeError, KeyError, TypeError, ValueError, AttributeError) as err:
            raise ValueError(f"cannot resume from {path}: its training state does not fit this run "
                             f"(the weights, optimiser or random states): {error_detail(err)}") from err

    def fit(self, stop_after: int | None = None) -> dict[str, Any]:
        """Train to ``train.epochs`` (or stop early after epoch ``stop_after``, leaving a resumable
        ``last.pt``), then evaluate ``best.pt``."""
        t, main = self.train, self.dist.is_main
        log = self.out / "log.csv"
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.yaml").write_text(yaml.safe_dump(self.cfg, sort_keys=False))
            self._write_log(log)  # on resume: exactly the epochs the checkpoint holds
        bs = t.batch_size
        val_loader = _loader(self.val_set, bs, False, collate=self.collate)
        while self.epoch < t.epochs:
            self.history.append(self._epoch(_loader(self.train_set, bs, True, self.generator, self.collate), val_loader))
            if main:
                save_checkpoint(self.out / "last.pt", self.state())
                if self.best["epoch"] == self.epoch and self.history[-1][self.key] is not None:
                    save_checkpoint(self.out / "best.pt", self.state())
                with log.open("a", newline="") as fh:
                    csv.writer(fh).writerow([self.history[-1][k] for k in self.log_fields])
            barrier(self.dist)
            if stop_after is not None and self.epoch >= stop_after:
                return {}
        return broadcast_from_main(self.finish() if main else None, self.dist)

    def _write_log(self, log: Path) -> None:
        write_log(log, self.log_fields, self.history)

    @torch.no_grad()
    def _encode_all(self, loader, desc: str) -> tuple[torch.Tensor, torch.Tensor]:
        """A training-free model's features ``[M, D]`` and labels ``[M]`` of a whole split."""
        feats, labels = [], []
        for batch in tqdm(loader, desc=desc, disable=not self.progress, leave=False):
            feats.append(self.model.encode(batch["points"].to(self.device)))
            labels.append(batch["label"].to(self.device))
        return torch.cat(feats), torch.cat(labels)

    def _memorize(self, train_loader, val_loader) -> None:
        """Fill a training-free model's feature memory with the training set (no augmentation);
        with ``train.gamma_grid``, choose its similarity sharpness on the validation split."""
        self.model.memorize(*self._encode_all(train_loader, "memory"))
        grid = self.train.gamma_grid
        if grid:
            gamma = self.model.select_gamma(*self._encode_all(val_loader, "gamma"), list(grid))
            self.cfg["model"]["gamma"] = gamma
            if self.progress:
                tqdm.write(f"gamma {gamma:g} (best validation accuracy over train.gamma_grid)")

    def _epoch(self, train_loader, val_loader) -> dict[str, Any]:
        t, start = self.train, time.time()
        if self.training_free:
            self._memorize(_loader(self.train_set, t.batch_size, False), val_loader)
            self.epoch += 1
            return self._after_epoch(val_loader, 0.0, 0.0, 0, 1, start)
        self.model.train()
        lr = self.opt.param_groups[0]["lr"]
        total, correct, seen = 0.0, 0, 0
        bar = tqdm(train_loader, desc=f"epoch {self.epoch + 1}/{t.epochs}", disable=not self.progress,
                   leave=False)
        options = t.options()  # the section as the task's mapping; unset keys take the task's defaults
        for batch in bar:
            with torch.autocast(self.device.type, dtype=self.amp or torch.float32, enabled=self.amp is not None):
                loss, ok, n = self.task.training_loss(self.net, batch, options, self.generator, self.rows)
            self._check_finite(loss)
            self.opt.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            if t.grad_clip:
                self.scaler.unscale_(self.opt)
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), t.grad_clip)
            self.scaler.step(self.opt)
            self.scaler.update()
            if t.schedule_per == "step":
                self.sched.step()
            total, correct, seen = total + float(loss.detach()) * n, correct + ok, seen + n
            bar.set_postfix(loss=f"{total / seen:.3f}", acc=f"{correct / seen:.3f}")
        if t.schedule_per == "epoch":
            self.sched.step()
        self.epoch += 1
        total, correct, seen = all_reduce_sum([total, correct, seen], self.dist)
        return self._after_epoch(val_loader, lr, total, int(correct), int(seen), start)

    def _check_finite(self, loss: torch.Tensor) -> None:
        """Stop (on every rank at once) when a loss is NaN or infinite."""
        bad = float(not torch.isfinite(loss.detach()))
        if self.dist.enabled:
            bad = all_reduce_sum([bad], self.dist)[0]
        if bad:
            raise FloatingPointError(f"non-finite loss at epoch {self.epoch + 1}; the last good "
                                     f"checkpoint is {self.out / 'last.pt'}")

    def _after_epoch(self, val_loader, lr, total, correct, seen, start) -> dict[str, Any]:
        vals = None
        if self.dist.is_main and len(self.val_set):  # every rank holds the same weights: validate once
            val = self.task.evaluate(self.model, val_loader, self.val_set, **self._eval_options())
            vals = {f"val_{m}": val[m] for m in self.task.LOG_METRICS}
        elif self.dist.is_main:  # no validation split (data.val_fraction=0): best.pt is the last epoch
            vals = {f"val_{m}": None for m in self.task.LOG_METRICS}
        vals = broadcast_from_main(vals, self.dist)
        if vals[self.key] is None:  # best.pt is written once, from last.pt, when training ends
            self.best = dict(vals, epoch=self.epoch)
        elif vals[self.key] > self.best[self.key]:  # best.pt is written by fit, with this epoch's row
            self.best = dict(vals, epoch=self.epoch)
        row = {"epoch": self.epoch, "lr": lr, "train_loss": total / max(seen, 1),
               "train_acc": correct / max(seen, 1), **vals, "seconds": round(time.time() - start, 2)}
        if self.progress:
            shown = "  ".join(f"{k} {v:.4f}" for k, v in vals.items() if v is not None)
            tqdm.write(f"epoch {self.epoch}: loss {row['train_loss']:.4f} train acc {row['train_acc']:.4f} "
                       f"{shown} ({row['seconds']}s)")
        return row

    def _eval_options(self, final: bool = False) -> dict[str, Any]:
        return eval_options(self.train, final)

    def finish(self) -> dict[str, Any]:
        """Evaluate ``best.pt`` on the test split (when the data set has one) and write metrics.json;
        without a validation split ``best.pt`` is a copy of the last epoch's ``last.pt``."""
        if not len(self.val_set):
            shutil.copyfile(self.out / "last.pt", self.out / "best.pt")
        best = model_from_checkpoint(load_checkpoint(self.out / "best.pt"), self.out / "best.pt").to(self.device)
        metrics = run_metrics(self.cfg, best, self.best, self.epoch, self._eval_options(final=True))
        (self.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        try:  # optional figure
            from .plots import training_curves

            training_curves(self.out / "log.csv", self.out / "curves.png")
        except ImportError:
            pass
        return metrics
