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
from ..tasks import classification as task
from .checkpoint import load_checkpoint, save_checkpoint

LOG_FIELDS = ["epoch", "lr", "train_loss", "train_oa", "val_oa", "val_macc", "seconds"]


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


def _loader(ds, batch_size: int, shuffle: bool, generator=None) -> DataLoader:
    return DataLoader(ds, batch_size=batch_size, shuffle=shuffle, drop_last=shuffle, generator=generator)


class Trainer:
    """Trains a classifier as the config says and writes ``out/{config.yaml, last.pt, best.pt,
    log.csv, metrics.json}``."""

    def __init__(self, cfg: dict[str, Any], out: str | Path, progress: bool = True):
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        t, d = cfg.setdefault("train", {}), cfg.setdefault("data", {})
        t.setdefault("seed", 0)
        self.generator = seed_everything(int(t["seed"]))
        n = int(d.get("num_points", cfg["model"].get("num_points", 1024)))
        opts = {k: v for k, v in d.items() if k.endswith("_size")}
        self.train_set = build_dataset(d["spec"], "train", n, seed=int(t["seed"]), **opts)
        self.val_set = build_dataset(d["spec"], "val", n, seed=int(t["seed"]), **opts)
        spec = {k: v for k, v in cfg["model"].items()}
        spec["num_classes"] = self.train_set.num_classes
        spec["num_points"] = n
        cfg["model"] = spec
        self.model = create_model(**spec)
        self.opt = make_optimizer(self.model.parameters(), t)
        self.sched = make_scheduler(self.opt, t)
        self.epoch, self.best = 0, {"val_oa": -1.0, "epoch": 0}

    def state(self) -> dict[str, Any]:
        return {"task": "classification", "model_config": self.cfg["model"], "config": self.cfg,
                "classes": list(self.train_set.classes), "model": self.model.state_dict(),
                "optimizer": self.opt.state_dict(), "scheduler": self.sched.state_dict(),
                "epoch": self.epoch, "best": self.best,
                "rng": {"torch": torch.get_rng_state(), "generator": self.generator.get_state()}}

    def resume(self, path: str | Path) -> None:
        ckpt = load_checkpoint(path)
        if ckpt.get("model_config") != self.cfg["model"]:
            raise ValueError(f"cannot resume from {path}: it was trained with a different model config")
        self.model.load_state_dict(ckpt["model"])
        self.opt.load_state_dict(ckpt["optimizer"])
        self.sched.load_state_dict(ckpt["scheduler"])
        self.epoch, self.best = int(ckpt["epoch"]), dict(ckpt["best"])
        torch.set_rng_state(ckpt["rng"]["torch"])
        self.generator.set_state(ckpt["rng"]["generator"])

    def fit(self, stop_after: int | None = None) -> dict[str, Any]:
        """Train to ``train.epochs`` (or stop early after epoch ``stop_after``, leaving a resumable
        ``last.pt``), then evaluate ``best.pt``."""
        t = self.cfg["train"]
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "config.yaml").write_text(yaml.safe_dump(self.cfg, sort_keys=False))
        log = self.out / "log.csv"
        if self.epoch == 0 or not log.exists():
            with log.open("w", newline="") as fh:
                csv.writer(fh).writerow(LOG_FIELDS)
        bs = int(t["batch_size"])
        val_loader = _loader(self.val_set, bs, False)
        while self.epoch < int(t["epochs"]):
            row = self._epoch(_loader(self.train_set, bs, True, self.generator), val_loader)
            with log.open("a", newline="") as fh:
                csv.writer(fh).writerow([row[k] for k in LOG_FIELDS])
            save_checkpoint(self.out / "last.pt", self.state())
            if stop_after is not None and self.epoch >= stop_after:
                return {}
        return self.finish()

    def _epoch(self, train_loader, val_loader) -> dict[str, Any]:
        t, start = self.cfg["train"], time.time()
        self.model.train()
        lr = self.opt.param_groups[0]["lr"]
        total, correct, seen = 0.0, 0, 0
        bar = tqdm(train_loader, desc=f"epoch {self.epoch + 1}/{t['epochs']}", disable=not self.progress,
                   leave=False)
        for batch in bar:
            loss, ok, n = task.training_loss(self.model, batch, t, self.generator)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"non-finite loss at epoch {self.epoch + 1}; the last good "
                                         f"checkpoint is {self.out / 'last.pt'}")
            self.opt.zero_grad(set_to_none=True)
            loss.backward()
            self.opt.step()
            total, correct, seen = total + float(loss.detach()) * n, correct + ok, seen + n
            bar.set_postfix(loss=f"{total / seen:.3f}", acc=f"{correct / seen:.3f}")
        self.sched.step()
        self.epoch += 1
        val = task.evaluate(self.model, val_loader, self.train_set.num_classes)
        if val["oa"] > self.best["val_oa"]:
            self.best = {"val_oa": val["oa"], "val_macc": val["macc"], "epoch": self.epoch}
            save_checkpoint(self.out / "best.pt", self.state())
        row = {"epoch": self.epoch, "lr": lr, "train_loss": total / max(seen, 1),
               "train_oa": correct / max(seen, 1), "val_oa": val["oa"], "val_macc": val["macc"],
               "seconds": round(time.time() - start, 2)}
        if self.progress:
            tqdm.write(f"epoch {self.epoch}: loss {row['train_loss']:.4f} train OA {row['train_oa']:.4f} "
                       f"val OA {val['oa']:.4f} mAcc {val['macc']:.4f} ({row['seconds']}s)")
        return row

    def finish(self) -> dict[str, Any]:
        """Evaluate ``best.pt`` on the test split (when the data set has one) and write metrics.json."""
        from .checkpoint import model_from_checkpoint

        best = model_from_checkpoint(load_checkpoint(self.out / "best.pt"), self.out / "best.pt")
        metrics = {"best_epoch": self.best["epoch"], "val_oa": self.best["val_oa"],
                   "val_macc": self.best.get("val_macc"), "epochs": self.epoch,
                   "params": sum(p.numel() for p in best.parameters() if p.requires_grad)}
        d, t = self.cfg["data"], self.cfg["train"]
        try:
            test = build_dataset(d["spec"], "test", int(d.get("num_points", 1024)), seed=int(t["seed"]),
                                 **{k: v for k, v in d.items() if k.endswith("_size")})
        except ValueError:
            test = None
        if test is not None:
            res = task.evaluate(best, _loader(test, int(t["batch_size"]), False), self.train_set.num_classes,
                                voting=int(t.get("voting", 0)), seed=int(t["seed"]))
            metrics.update(test_oa=res["oa"], test_macc=res["macc"])
        (self.out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        return metrics
