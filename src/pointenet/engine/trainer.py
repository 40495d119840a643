"""The training loop: optimiser and schedule from the config, per-epoch validation, checkpoints,
``log.csv``, ``metrics.json``, resume, seeding and progress bars."""

from __future__ import annotations

import csv
import json
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml
from torch.utils.data import DataLoader
from tqdm import tqdm

from ..data.spec import build_dataset
from ..models import create_model
from ..tasks import task_for
from ..nn.layers import sync_batchnorm
from .checkpoint import load_checkpoint, save_checkpoint
from .distributed import (all_reduce_sum, barrier, broadcast_from_main, init_distributed,
                          shard_rows)


def seed_everything(seed: int) -> torch.Generator:
    """Seed Python, NumPy and torch; return a torch generator for augmentation and shuffling."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)
    return torch.Generator().manual_seed(seed)


def make_optimizer(params, cfg: dict[str, Any]) -> torch.optim.Optimizer:
    name, lr, wd = cfg.get("optimizer", "sgd").lower(), float(cfg["lr"]), float(cfg.get("weight_decay", 0.0))
    if name == "sgd":
        return torch.optim.SGD(params, lr=lr, momentum=float(cfg.get("momentum", 0.9)), weight_decay=wd)
    if name == "adam":
        return torch.optim.Adam(params, lr=lr, weight_decay=wd)
    if name == "adamw":
        return torch.optim.AdamW(params, lr=lr, weight_decay=wd)
    raise ValueError(f"unknown optimizer {name!r}; choose sgd, adam or adamw")


def make_scheduler(opt: torch.optim.Optimizer, cfg: dict[str, Any]):
    name, epochs = cfg.get("scheduler", "cosine"), int(cfg["epochs"])
    if name == "cosine":
        return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=epochs, eta_min=float(cfg.get("min_lr", 0.0)))
    if name == "step":
        return torch.optim.lr_scheduler.StepLR(opt, step_size=int(cfg.get("step_size", 40)),
                                               gamma=float(cfg.get("gamma", 0.5)))
    raise ValueError(f"unknown scheduler {name!r}; choose cosine or step")


def select_device(name: str = "auto") -> torch.device:
    """``train.device``: ``auto`` (CUDA when available), ``cpu``, ``cuda`` or ``cuda:N``."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    device = torch.device(name)
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(f"train.device={name!r} but CUDA is not available; use train.device=cpu")
    return device


AMP_DTYPES = {"off": None, "bf16": torch.bfloat16, "fp16": torch.float16}


def _loader(ds, batch_size: int, shuffle: bool, generator=None, collate=None) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, drop_last=shuffle, generator=generator,
                      collate_fn=collate)


def data_options(data_cfg: dict[str, Any]) -> dict[str, Any]:
    """The loader options of a config's ``data`` section (everything but ``spec`` and ``num_points``)."""
    return {k: v for k, v in data_cfg.items() if k not in ("spec", "num_points")}


def build_split(cfg: dict[str, Any], split: str, spec: str | None = None):
    d = cfg["data"]
    n = int(d.get("num_points", cfg["model"].get("num_points", 1024)))
    return build_dataset(spec or d["spec"], split, n, seed=int(cfg["train"].get("seed", 0)), **data_options(d))


class Trainer:
    """Trains a model as the config says (the task follows from the model: classification or part
    segmentation) and writes ``out/{config.yaml, last.pt, best.pt, log.csv, metrics.json}``.

    Under ``torchrun`` it trains data-parallel (see :mod:`pointenet.engine.distributed`); on CUDA
    ``train.amp: bf16 | fp16`` turns on mixed precision (ignored on CPU).
    """

    def __init__(self, cfg: dict[str, Any], out: str | Path, progress: bool = True):
        self.cfg, self.out = cfg, Path(out)
        t, d = cfg.setdefault("train", {}), cfg.setdefault("data", {})
        t.setdefault("seed", 0)
        self.device = select_device(str(t.get("device", "auto")))
        self.dist = init_distributed(self.device)
        if self.device.type == "cuda" and self.dist.enabled:
            self.device = torch.device("cuda", self.dist.local_rank)
            torch.cuda.set_device(self.device)
        self.progress = progress and self.dist.is_main
        self.task_name, self.task = task_for(cfg["model"]["name"])
        self.collate = getattr(self.task, "collate", None)  # variable-size batches (detection)
        self.generator = seed_everything(int(t["seed"]))
        self.train_set, self.val_set = build_split(cfg, "train"), build_split(cfg, "val")
        spec = dict(cfg["model"], **self.task.model_args(self.train_set))
        spec["num_points"] = int(d.get("num_points", spec.get("num_points", 1024)))
        cfg["model"] = spec
        self.model = create_model(**spec).to(self.device)
        self.training_free = not any(p.requires_grad for p in self.model.parameters())
        self.opt = self.sched = None
        if self.training_free:  # Point-NN: one pass over the training set fills its memory
            t["epochs"] = 1
        else:
            self.opt = make_optimizer(self.model.parameters(), t)
            self.sched = make_scheduler(self.opt, t)
        self.rows = shard_rows(int(t["batch_size"]), self.dist) if self.dist.enabled else slice(None)
        self.net = self._parallel(bool(t.get("sync_bn", True)))
        amp = t.get("amp", "off")
        amp = "off" if amp in (False, None) else str(amp)  # YAML reads a bare `off` as False
        if amp not in AMP_DTYPES:
            raise ValueError(f"train.amp={amp!r}; choose off, bf16 or fp16")
        self.amp = AMP_DTYPES[amp] if self.device.type == "cuda" else None
        self.scaler = torch.amp.GradScaler("cuda", enabled=self.amp is torch.float16)
        self.key = f"val_{self.task.PRIMARY}"
        self.log_fields = (["epoch", "lr", "train_loss", "train_acc"]
                           + [f"val_{m}" for m in self.task.LOG_METRICS] + ["seconds"])
        self.epoch, self.best, self.history = 0, {self.key: -1.0, "epoch": 0}, []

    def _parallel(self, sync_bn: bool) -> torch.nn.Module:
        """The module the training step calls: ``self.model``, or its DDP wrapper under torchrun."""
        if not self.dist.enabled or self.training_free:
            return self.model
        sync_batchnorm(self.model, sync_bn)
        ids = [self.device.index] if self.device.type == "cuda" else None
        # The presets allocate surface branches they never use (keep_unused, as released).
        unused = bool(self.cfg["train"].get("find_unused_parameters", self.cfg["model"].get("keep_unused", False)))
        return torch.nn.parallel.DistributedDataParallel(self.model, device_ids=ids, find_unused_parameters=unused)

    def state(self) -> dict[str, Any]:
        return {"task": self.task_name, "model_config": self.cfg["model"], "config": self.cfg,
                **self.task.dataset_info(self.train_set), "model": self.model.state_dict(),
                "optimizer": self.opt.state_dict() if self.opt else None,
                "scheduler": self.sched.state_dict() if self.sched else None,
                "epoch": self.epoch, "best": self.best, "history": self.history,
                "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state()}}

    def resume(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path)
        if ckpt.get("model_config") != self.cfg["model"]:
            raise ValueError(f"cannot resume from {path}: it was trained with a different model config")
        self.model.load_state_dict(ckpt["model"])
        if self.opt is not None:
            self.opt.load_state_dict(ckpt["optimizer"])
            self.sched.load_state_dict(ckpt["scheduler"])
        self.epoch, self.best = int(ckpt["epoch"]), dict(ckpt["best"])
        self.history = list(ckpt.get("history", []))
        torch.set_rng_state(ckpt["rng"]["torch"])
        self.generator.set_state(ckpt["rng"]["generator"])

    def fit(self, stop_after: int | None = None) -> dict[str, Any]:
        """Train to ``train.epochs`` (or stop early after epoch ``stop_after``, leaving a resumable
        ``last.pt``), then evaluate ``best.pt``."""
        t, main = self.cfg["train"], self.dist.is_main
        log = self.out / "log.csv"
        if main:
            self.out.mkdir(parents=True, exist_ok=True)
            (self.out / "config.yaml").write_text(yaml.safe_dump(self.cfg, sort_keys=False))
            self._write_log(log)  # on resume: exactly the epochs the checkpoint holds
        bs = int(t["batch_size"])
        val_loader = _loader(self.val_set, bs, False, collate=self.collate)
        while self.epoch < int(t["epochs"]):
            self.history.append(self._epoch(_loader(self.train_set, bs, True, self.generator, self.collate), val_loader))
            if main:
                save_checkpoint(self.out / "last.pt", self.state())
                with log.open("a", newline="") as fh:
                    csv.writer(fh).writerow([self.history[-1][k] for k in self.log_fields])
            barrier(self.dist)
            if stop_after is not None and self.epoch >= stop_after:
                return {}
        return broadcast_from_main(self.finish() if main else None, self.dist)

    def _write_log(self, log: Path) -> None:
        with log.open("w", newline="") as fh:
            writer = csv.writer(fh)
            writer.writerow(self.log_fields)
            writer.writerows([row[k] for k in self.log_fields] for row in self.history)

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
        grid = self.cfg["train"].get("gamma_grid")
        if grid:
            gamma = self.model.select_gamma(*self._encode_all(val_loader, "gamma"), list(grid))
            self.cfg["model"]["gamma"] = gamma
            if self.progress:
                tqdm.write(f"gamma {gamma:g} (best validation accuracy over train.gamma_grid)")

    def _epoch(self, train_loader, val_loader) -> dict[str, Any]:
        t, start = self.cfg["train"], time.time()
        if self.training_free:
            self._memorize(_loader(self.train_set, int(t["batch_size"]), False), val_loader)
            self.epoch += 1
            return self._after_epoch(val_loader, 0.0, 0.0, 0, 1, start)
        self.model.train()
        lr = self.opt.param_groups[0]["lr"]
        total, correct, seen = 0.0, 0, 0
        bar = tqdm(train_loader, desc=f"epoch {self.epoch + 1}/{t['epochs']}", disable=not self.progress,
                   leave=False)
        for batch in bar:
            with torch.autocast(self.device.type, dtype=self.amp or torch.float32, enabled=self.amp is not None):
                loss, ok, n = self.task.training_loss(self.net, batch, t, self.generator, self.rows)
            self._check_finite(loss)
            self.opt.zero_grad(set_to_none=True)
            self.scaler.scale(loss).backward()
            self.scaler.step(self.opt)
            self.scaler.update()
            total, correct, seen = total + float(loss.detach()) * n, correct + ok, seen + n
            bar.set_postfix(loss=f"{total / seen:.3f}", acc=f"{correct / seen:.3f}")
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
        if self.dist.is_main:  # every rank holds the same weights: validate once
            val = self.task.evaluate(self.model, val_loader, self.val_set, **self._eval_options())
            vals = {f"val_{m}": val[m] for m in self.task.LOG_METRICS}
        vals = broadcast_from_main(vals, self.dist)
        if vals[self.key] > self.best[self.key]:
            self.best = dict(vals, epoch=self.epoch)
            if self.dist.is_main:
                save_checkpoint(self.out / "best.pt", self.state())
        row = {"epoch": self.epoch, "lr": lr, "train_loss": total / max(seen, 1),
               "train_acc": correct / max(seen, 1), **vals, "seconds": round(time.time() - start, 2)}
        if self.progress:
            shown = "  ".join(f"{k} {v:.4f}" for k, v in vals.items())
            tqdm.write(f"epoch {self.epoch}: loss {row['train_loss']:.4f} train acc {row['train_acc']:.4f} "
                       f"{shown} ({row['seconds']}s)")
        return row

    def _eval_options(self, final: bool = False) -> dict[str, Any]:
        t = self.cfg["train"]
        opts = {"protocol": t.get("miou_protocol", "pointnet2"), "seed": int(t["seed"])}
        if final:
            opts["voting"] = int(t.get("voting", 0))
        return opts

    def finish(self) -> dict[str, Any]:
        """Evaluate ``best.pt`` on the test split (when the data set has one) and write metrics.json."""
        from .checkpoint import model_from_checkpoint

        best = model_from_checkpoint(load_checkpoint(self.out / "best.pt"), self.out / "best.pt").to(self.device)
        metrics = {"task": self.task_name, "best_epoch": self.best["epoch"], "epochs": self.epoch,
                   **{k: v for k, v in self.best.items() if k != "epoch"},
                   "params": sum(p.numel() for p in best.parameters() if p.requires_grad)}
        try:
            test = build_split(self.cfg, "test")
        except ValueError:
            test = None
        if test is not None:
            loader = _loader(test, int(self.cfg["train"]["batch_size"]), False, collate=self.collate)
            res = self.task.evaluate(best, loader, test,
                                     **self._eval_options(final=True))
            metrics.update({f"test_{m}": res[m] for m in self.task.LOG_METRICS})
        (self.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        try:  # optional figure
            from .plots import training_curves

            training_curves(self.out / "log.csv", self.out / "curves.png")
        except ImportError:
            pass
        return metrics
