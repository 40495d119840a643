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

# Same seed, same global batch, no dropout (its masks are drawn per rank), synced batch norm; three
# epochs of 4 steps per task. The two runs differ by float rounding (sums over each rank's rows,
# then over ranks), and rounding-level differences flip near-tied max-pooling arg-maxes now and
# then, after which the trajectories drift apart (AdamW also turns the rounding noise of the
# zero-gradient biases before batch norm into full-size steps). Measured over these 12 steps: the
# per-epoch training losses agree to 5e-6 relative (classification) and 4e-5 (part segmentation);
# with dropout on, 2e-2 by the second epoch. Exactness itself is checked step-wise in
# test_ddp_step_gradients_equal_one_process. Detection is not covered: its stage-2 RoI sampling and
# box jitter draw from each rank's own random stream, so a 2-process run follows another trajectory
# (2.6 % apart in loss after one epoch of a tiny detector).
COMMON = ["train.epochs=3", "model.dropout=0", "train.sync_bn=true", "train.device=cpu"]
SEG = ["--preset", "synthetic-parts", "model.num_points=128", "data.num_points=128", "model.embed_dim=12",
       "model.k=8", "model.reducers=[4,4]", "model.dim_expansion=[2,2]", "model.blocks=[1,1]",
       "model.surface_neighbours=[8,null]", "model.decoder_dims=[24,16]", "model.decoder_blocks=[1,1]",
       "data.train_size=32", "data.val_size=8", "data.test_size=8", "train.batch_size=8"]
JOBS = {  # task: (train arguments, validation metric, its resolution: one shape of the val split)
    "classification": ([*TINY, "data.train_size=64", *COMMON], "val_oa", 1 / 24),
    "partseg": ([*SEG, *COMMON], "val_inst_miou", 1 / 8),
}
LOSS_RTOL = 1e-3  # stated tolerance on every epoch's training loss (25x the largest measured gap)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _log(run) -> list[dict]:
    with open(run / "log.csv") as fh:
        return list(csv.DictReader(fh))


def _train(out, job: list[str], nproc: int) -> subprocess.CompletedProcess:
    launch = ([] if nproc == 1 else
              ["-m", "torch.distributed.run", "--nproc_per_node", str(nproc), "--master_port", str(_free_port())])
    return subprocess.run([sys.executable, *launch, "-m", "pointenet", "train", "--out", str(out), "--no-progress",
                           "--json", *job], capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"),
                          timeout=600)


@pytest.mark.skipif(not dist.is_available(), reason="torch.distributed is not available")
@pytest.mark.parametrize("task", sorted(JOBS))
def test_ddp_reproduces_the_single_process_loss_curve(tmp_path, task):
    job, metric, resolution = JOBS[task]
    single = _train(tmp_path / "one", job, 1)
    assert single.returncode == 0, single.stderr[-3000:]
    ddp = _train(tmp_path / "two", job, 2)
    assert ddp.returncode == 0, ddp.stderr[-3000:]
    one = json.loads(single.stdout.strip().splitlines()[-1])
    two = [json.loads(line) for line in ddp.stdout.strip().splitlines() if line.startswith("{")]
    assert len(two) == 1, "only rank 0 prints"
    two = two[0]
    assert one["task"] == two["task"] == task
    curves = list(zip(_log(tmp_path / "one"), _log(tmp_path / "two"), strict=True))
    assert [int(a["epoch"]) for a, _ in curves] == [1, 2, 3]
    losses = [float(a["train_loss"]) for a, _ in curves]
    assert losses[-1] < losses[0]  # a curve, not a constant
    for a, b in curves:
        assert float(b["train_loss"]) == pytest.approx(float(a["train_loss"]), rel=LOSS_RTOL)
        assert abs(float(b[metric]) - float(a[metric])) <= resolution + 1e-9
    test_metric = "test_" + metric.removeprefix("val_")
    assert abs(two[test_metric] - one[test_metric]) <= resolution + 1e-9
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == sorted(p.name for p in (tmp_path / "one").iterdir())


def _sync_bn_worker(rank, world, port, x, out):
    from pointenet.nn.fused import sync_batchnorm
    from pointenet.nn.layers import LinearBN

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


def _ddp_step_worker(rank, world, port, x, target, out):
    from pointenet.nn.fused import sync_batchnorm

    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=world)
    model = sync_batchnorm(_float64_model())
    n = x.shape[0] // world
    rows = slice(rank * n, (rank + 1) * n)
    net = torch.nn.parallel.DistributedDataParallel(model)
    torch.nn.functional.cross_entropy(net(x[rows]), target[rows]).backward()
    torch.save([p.grad for p in model.parameters()], out / f"grads{rank}.pt")
    dist.destroy_process_group()


def _float64_model():
    from pointenet.models import create_model

    torch.manual_seed(0)
    return create_model("pointenet-cls", num_classes=5, num_points=128, embed_dim=12, k=8, reducers=(2, 2, 2),
                        dim_expansion=(2, 2, 1), blocks=(1, 1, 1), surface_neighbours=(8, 4, None),
                        head_dims=(32,), dropout=0.0).double().train()


def test_ddp_step_gradients_equal_one_process(tmp_path):
    """One training step under DDP on two gloo ranks (synced batch norm, the fused training
    kernels) gives the gradients of one process on the whole batch, in float64."""
    g = torch.Generator().manual_seed(1)
    x = torch.rand(8, 128, 3, generator=g, dtype=torch.float64)
    target = torch.randint(0, 5, (8,), generator=g)
    torch.multiprocessing.spawn(_ddp_step_worker, args=(2, _free_port(), x, target, tmp_path), nprocs=2)
    model = _float64_model()
    torch.nn.functional.cross_entropy(model(x), target).backward()
    want = [p.grad for p in model.parameters()]
    scale = max(w.abs().max() for w in want)
    for r in range(2):
        for got, w in zip(torch.load(tmp_path / f"grads{r}.pt"), want):
            assert (got - w).abs().max() <= 1e-9 * scale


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
