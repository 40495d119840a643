"""Training-step and inference time per frame of the four Table 7 presets, measured in one process,
interleaved (round r times every preset once), so that they share the machine's conditions.

    OMP_NUM_THREADS=1 python scripts/table7_speed.py [ROUNDS] [CACHE]

Prints one markdown row per preset: median seconds per training frame (batch 2, forward +
backward + AdamW step) and per inference frame (batch 1).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import torch

from pointenet.engine.config import load_config
from pointenet.engine.trainer import build_split
from pointenet.models import create_model
from pointenet.tasks import detection as T

PRESETS = ("det-sim", "det-sim-mge", "det-sim-mge-dse-nod", "det-sim-mge-dse")


def main(rounds: int = 5, cache: str = "runs/det-ablation/cache") -> None:
    torch.set_num_threads(1)
    cfgs = {p: load_config(p, overrides=[f"data.cache={cache}"]) for p in PRESETS}
    ds = build_split(cfgs["det-sim"], "train")
    batches = [T.collate([ds[2 * i], ds[2 * i + 1]]) for i in range(rounds)]
    models, opts = {}, {}
    for p, cfg in cfgs.items():
        torch.manual_seed(0)
        spec = dict(cfg["model"], classes=list(ds.classes))
        models[p] = create_model(**spec)
        opts[p] = torch.optim.AdamW(models[p].parameters(), lr=1e-3)
    train_t = {p: [] for p in PRESETS}
    infer_t = {p: [] for p in PRESETS}
    for r in range(rounds + 1):                      # round 0 warms up
        for p in PRESETS:
            m = models[p].train()
            t = time.perf_counter()
            loss, _, _ = T.training_loss(m, batches[r % rounds], cfgs[p]["train"], None)
            opts[p].zero_grad()
            loss.backward()
            opts[p].step()
            dt = time.perf_counter() - t
            m.eval()
            t = time.perf_counter()
            with torch.no_grad():
                m(batches[r % rounds]["points"][:1])
            if r:
                train_t[p].append(dt / 2)
                infer_t[p].append(time.perf_counter() - t)
    print("| preset | train s / frame | inference s / frame |")
    print("| --- | ---: | ---: |")
    for p in PRESETS:
        print(f"| `{p}` | {np.median(train_t[p]):.3f} | {np.median(infer_t[p]):.3f} |")


if __name__ == "__main__":
    main(*(int(a) if i == 0 else a for i, a in enumerate(sys.argv[1:])))
