"""Distributed data-parallel training: two gloo processes reproduce one process."""

import csv
import json
import os
import socket
import subprocess
import sys

import pytest
import torch
import torch.distributed as dist

from conftest import TINY

# Same seed, same global batch (16), no dropout (its masks are drawn per rank), synced batch norm.
JOB = [*TINY, "train.epochs=3", "model.dropout=0", "train.sync_bn=true", "train.device=cpu"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log(run) -> list[dict]:
    with open(run / "log.csv") as fh:
        return list(csv.DictReader(fh))


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed is not available")
def test_ddp_matches_single_process(tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    single = subprocess.run([sys.executable, "-m", "pointenet", "train", "--out", str(tmp_path / "one"),
                             "--no-progress", "--json", *JOB], capture_output=True, text=True, env=env,
                            timeout=600)
    assert single.returncode == 0, single.stderr
    ddp = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                          "--master_port", str(_free_port()), "-m", "pointenet", "train",
                          "--out", str(tmp_path / "two"), "--no-progress", "--json", *JOB],
                         capture_output=True, text=True, env=env, timeout=600)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one = json.loads(single.stdout.strip().splitlines()[-1])
    two = [json.loads(line) for line in ddp.stdout.strip().splitlines() if line.startswith("{")]
    assert len(two) == 1, "only rank 0 prints"
    two = two[0]
    # Stated tolerance: the per-epoch training loss agrees to 1e-3 relative (float reduction order
    # differs between one and two processes), accuracies to one shape in 24.
    for a, b in zip(_log(tmp_path / "one"), _log(tmp_path / "two"), strict=True):
        assert float(b["train_loss"]) == pytest.approx(float(a["train_loss"]), rel=1e-3)
        assert abs(float(b["val_oa"]) - float(a["val_oa"])) <= 1 / 24 + 1e-9
    assert abs(two["test_oa"] - one["test_oa"]) <= 1 / 24 + 1e-9
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())


def _sync_bn_worker(rank, world, port, x, out):
    from pointenet.nn.layers import LinearBN, sync_batchnorm

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    torch.manual_seed(0)
    layer = sync_batchnorm(LinearBN(x.shape[1], 5))
    n = x.shape[0] // world
    xs = x[rank * n:(rank + 1) * n].clone().requires_grad_(True)
    y = layer(xs)
    (y * torch.arange(y.numel()).reshape(y.shape).add(rank * y.numel()).sin()).sum().backward()
    grads = [p.grad.clone() for p in layer.parameters()]
    for g in grads:
        dist.all_reduce(g)  # what DDP does (it then divides by the world size)
    torch.save({"y": y.detach(), "dx": xs.grad, "grads": grads, "running": layer.bn.running_var.clone()},
               out / f"rank{rank}.pt")
    dist.destroy_process_group()


def test_sync_batchnorm_equals_full_batch(tmp_path):
    """Synced fused batch norm on two halves == plain batch norm on the whole batch (forward, input
    gradients, summed parameter gradients, running statistics)."""
    from pointenet.nn.layers import LinearBN

    torch.manual_seed(1)
    x = torch.randn(12, 4) * 3 + 1
    torch.multiprocessing.spawn(_sync_bn_worker, args=(2, _free_port(), x, tmp_path), nprocs=2)
    parts = [torch.load(tmp_path / f"rank{r}.pt") for r in range(2)]
    torch.manual_seed(0)
    ref = LinearBN(4, 5)
    xr = x.clone().requires_grad_(True)
    y = ref(xr)
    (y * torch.arange(y.numel()).reshape(y.shape).sin()).sum().backward()
    torch.testing.assert_close(torch.cat([p["y"] for p in parts]), y.detach(), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(torch.cat([p["dx"] for p in parts]), xr.grad, rtol=1e-5, atol=1e-5)
    for got, want in zip(parts[0]["grads"], [p.grad for p in ref.parameters()]):
        torch.testing.assert_close(got, want, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(parts[0]["running"], ref.bn.running_var)


def test_amp_flag_leaves_cpu_training_unchanged(tmp_path):
    """``train.amp`` is a CUDA feature: on CPU a bf16 run is the fp32 run, bit for bit."""
    from pointenet.engine.config import load_config
    from pointenet.engine.trainer import Trainer

    logs = []
    for amp in ("off", "bf16"):
        cfg = load_config(None, None, [*TINY, "train.epochs=1", "train.device=cpu", f"train.amp={amp}"])
        Trainer(cfg, tmp_path / amp, progress=False).fit()
        logs.append([{k: v for k, v in row.items() if k != "seconds"} for row in _log(tmp_path / amp)])
    assert logs[0] == logs[1]
    with pytest.raises(ValueError, match="train.amp"):
        Trainer(load_config(None, None, [*TINY, "train.amp=fp8"]), tmp_path / "bad", progress=False)
