"""Learning-rate schedules (per epoch or per step, with warm-up) against their formulas, and
gradient clipping in the training loop."""

import math

import pytest
import torch

from pointenet.engine.trainer import make_scheduler, warmup_cosine


def _lrs(cfg: dict, steps: int, steps_per_epoch: int = 1) -> list[float]:
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=cfg["lr"])
    sched = make_scheduler(opt, cfg, steps_per_epoch)
    out = []
    for _ in range(steps):
        out.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    return out


def test_default_epoch_cosine_is_the_closed_form():
    cfg = dict(epochs=5, batch_size=2, lr=0.1, min_lr=0.01)
    want = [0.01 + 0.09 * 0.5 * (1 + math.cos(math.pi * e / 5)) for e in range(5)]
    assert _lrs(cfg, 5) == pytest.approx(want, rel=1e-12)


def test_per_step_cosine_with_warmup_is_the_closed_form():
    cfg = dict(epochs=3, batch_size=2, lr=0.2, min_lr=0.0, schedule_per="step", warmup_epochs=0.5)
    got = _lrs(cfg, 12, steps_per_epoch=4)
    warm = [0.2 * 1 / 2, 0.2 * 2 / 2]  # two warm-up steps (half of a 4-step epoch)
    rest = [0.1 * (1 + math.cos(math.pi * i / 10)) for i in range(10)]
    assert got == pytest.approx(warm + rest, rel=1e-12)
    assert len(set(got)) >= 10  # a new learning rate at (nearly) every step, not three


def test_warmup_cosine_ends_at_min_lr_and_never_exceeds_lr():
    lrs = [warmup_cosine(i, 100, 10, 0.5, 0.005) for i in range(101)]
    assert max(lrs) == pytest.approx(0.5) and lrs[-1] == pytest.approx(0.005)
    assert all(b >= a for a, b in zip(lrs[:10], lrs[1:11]))  # rises during the warm-up


def test_bad_schedule_options_are_refused():
    with pytest.raises(ValueError, match="schedule_per"):
        _lrs(dict(epochs=2, batch_size=2, lr=0.1, schedule_per="batch"), 1)
    with pytest.raises(ValueError, match="needs train.scheduler=cosine"):
        _lrs(dict(epochs=2, batch_size=2, lr=0.1, schedule_per="step", scheduler="step"), 1)


def test_grad_clip_bounds_every_update(tmp_path):
    """With the gradient norm clipped to 1e-6, SGD (lr 0.1, momentum 0.9, no weight decay) moves
    the weights by at most lr * clip * sum of the momentum factors per step; without clipping the
    same run moves them by orders of magnitude more."""
    from pointenet.engine.config import load_config
    from pointenet.engine.trainer import Trainer

    from conftest import TINY

    def moved(clip, out):
        cfg = load_config(overrides=[*TINY, "train.epochs=1", "train.optimizer=sgd", "train.momentum=0.9",
                                     "train.weight_decay=0", "train.lr=0.1",
                                     f"train.grad_clip={clip}"])
        trainer = Trainer(cfg, out, progress=False)
        before = torch.cat([p.detach().flatten().clone() for p in trainer.model.parameters()])
        trainer.fit()
        model = torch.load(out / "last.pt", weights_only=False)["model"]
        after = torch.cat([model[k].flatten() for k, _ in trainer.model.named_parameters()])
        return float((after - before).norm()), len(trainer.train_set) // trainer.train.batch_size

    clipped, steps = moved("1.0e-6", tmp_path / "a")
    bound = 0.1 * 1e-6 * sum(sum(0.9 ** j for j in range(k + 1)) for k in range(steps))
    assert clipped <= bound * 1.01
    free, _ = moved("null", tmp_path / "b")
    assert free > 1000 * bound
