"""Test-time voting (scale / rotate / resample views run as one batch), ensembles, the validation
protocol's perturbations and the training-time point resampling, against explicit oracles."""

import json

import numpy as np
import pytest
import torch
from torch import nn

from pointenet.data.transforms import augment, perturb_points, rotate_z, scale_translate
from pointenet.tasks.classification import (VOTE_SCALE, predict_logits, predict_probabilities,
                                            vote_views)


class PerCloudNet(nn.Module):
    """A stand-in classifier whose output depends on each cloud alone, non-linearly on every point."""

    def __init__(self, seed: int, num_points: int = 16, classes: int = 5):
        super().__init__()
        torch.manual_seed(seed)
        self.num_points = num_points
        self.mlp = nn.Sequential(nn.Linear(3, 8), nn.Tanh(), nn.Linear(8, classes))

    def forward(self, x):
        assert x.shape[1] == self.num_points
        return self.mlp(x).amax(1)


def _matches(view: torch.Tensor, cloud: torch.Tensor) -> torch.Tensor:
    """For each row of ``view [n, 3]`` the index of the equal row of ``cloud [N, 3]``."""
    d = (view[:, None] - cloud[None]).abs().sum(-1)
    assert d.min(1).values.max() == 0
    return d.argmin(1)


def test_vote_views_view_zero_is_the_input_and_resample_draws_distinct_points():
    pts = torch.rand(2, 40, 3, generator=torch.Generator().manual_seed(0))
    views = vote_views(pts, 16, 3, ("resample",), torch.Generator().manual_seed(1))
    assert views.shape == (8, 16, 3)
    assert torch.equal(views[:2], pts[:, :16])
    for v in range(1, 4):
        for b in range(2):
            idx = _matches(views[2 * v + b], pts[b])
            assert len(idx.unique()) == 16  # a subset, no point twice
            assert not torch.equal(idx, torch.arange(16))  # not the first 16 again


def test_rotate_votes_turn_about_z_only():
    pts = torch.randn(3, 16, 3, generator=torch.Generator().manual_seed(0))
    views = vote_views(pts, 16, 2, ("rotate",), torch.Generator().manual_seed(2)).view(3, 3, 16, 3)
    for v in (1, 2):
        assert torch.allclose(views[v, ..., 2], pts[..., 2])
        assert torch.allclose(views[v, ..., :2].norm(dim=-1), pts[..., :2].norm(dim=-1), atol=1e-6)
        angle = torch.atan2(views[v, :, 0, 1], views[v, :, 0, 0]) - torch.atan2(pts[:, 0, 1], pts[:, 0, 0])
        angle = torch.remainder(angle + torch.pi, 2 * torch.pi) - torch.pi
        assert 0 < angle.abs().max() <= np.deg2rad(15) + 1e-5


def test_scale_votes_equal_separate_passes_of_the_authors_votes():
    """The batched vote against the authors' loop: one pass per scaled copy, summed, divided."""
    model = PerCloudNet(0).eval()
    pts = torch.randn(4, 16, 3, generator=torch.Generator().manual_seed(0))
    got = predict_logits(model, pts, 5, torch.Generator().manual_seed(3), ("scale",), max_batch=7)
    g = torch.Generator().manual_seed(3)
    want = model(pts)
    for _ in range(5):
        want = want + model(scale_translate(pts, g, VOTE_SCALE, 0.0))
    torch.testing.assert_close(got, want / 6, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(predict_logits(model, pts, 0), model(pts), rtol=0, atol=0)


def test_votes_of_a_pointenet_do_not_depend_on_batching():
    """All views in one batch or one view per pass: the same logits (eval mode, per-cloud model)."""
    from pointenet.models import create_model

    torch.manual_seed(0)
    model = create_model("pointenet-cls", num_classes=4, num_points=64, embed_dim=12, k=8,
                         reducers=[2, 2], dim_expansion=[2, 1], blocks=[1, 1],
                         surface_neighbours=[8, None], head_dims=[16]).eval()
    pts = torch.rand(3, 96, 3, generator=torch.Generator().manual_seed(5))
    kinds = ("resample", "rotate", "scale")
    batched = predict_logits(model, pts, 4, torch.Generator().manual_seed(9), kinds, max_batch=64)
    views = vote_views(pts, 64, 4, kinds, torch.Generator().manual_seed(9))
    one_by_one = torch.stack([model(v[None])[0] for v in views]).view(5, 3, -1).mean(0)
    torch.testing.assert_close(batched, one_by_one, rtol=1e-4, atol=1e-5)


def test_ensemble_is_the_mean_of_the_members_probabilities():
    a, b = PerCloudNet(0).eval(), PerCloudNet(1).eval()
    pts = torch.randn(6, 16, 3, generator=torch.Generator().manual_seed(0))
    got = predict_probabilities([a, b], pts)
    want = (a(pts).softmax(-1) + b(pts).softmax(-1)) / 2
    torch.testing.assert_close(got, want)
    torch.testing.assert_close(predict_probabilities([a, a], pts), a(pts).softmax(-1))


def test_density_perturbation_samples_one_side_more_densely():
    pts = torch.rand(4, 4000, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    out = perturb_points(pts, ["density"], 1000, torch.Generator().manual_seed(7))
    u = nn.functional.normalize(torch.randn(4, 1, 3, generator=torch.Generator().manual_seed(7)), dim=-1)
    for b in range(4):
        idx = _matches(out[b], pts[b])
        assert len(idx.unique()) == 1000
    # uniform in the cube the mean of <x, u> is 0; the weights 0.1 .. 1 push it well above 0.1
    assert ((out * u).sum(-1).mean(1) > 0.1).all()
    assert ((pts * u).sum(-1).mean(1).abs() < 0.05).all()


def test_geometric_perturbations_keep_the_first_points_and_change_them_as_named():
    pts = torch.randn(2, 50, 3, generator=torch.Generator().manual_seed(0))
    g = torch.Generator().manual_seed(1)
    scaled = perturb_points(pts, ["scale"], 20, g)
    ratio = scaled / pts[:, :20]
    assert torch.allclose(ratio, ratio[:, :1].expand_as(ratio), atol=1e-5)  # one factor per axis
    assert ((ratio[:, 0] >= 0.8 - 1e-6) & (ratio[:, 0] <= 1.25 + 1e-6)).all()
    jittered = perturb_points(pts, ["jitter"], 20, g)
    assert 0 < (jittered - pts[:, :20]).abs().max() <= 0.03 + 1e-6
    with pytest.raises(ValueError, match="unknown perturbation"):
        perturb_points(pts, ["blur"], 20, g)


def test_jitter_augmentation_is_clipped_gaussian_noise_on_xyz_only():
    """``augment: [jitter]`` adds N(0, sigma) noise clipped at ``clip`` to xyz and leaves the other
    columns alone; the configured sigma and clip are the ones used."""
    pts = torch.randn(8, 4000, 6, generator=torch.Generator().manual_seed(0))
    cfg = {"augment": ["jitter"], "jitter_sigma": 0.02, "jitter_clip": 0.03}
    (out,) = augment(pts, cfg, torch.Generator().manual_seed(1))
    noise = out[..., :3] - pts[..., :3]
    assert torch.equal(out[..., 3:], pts[..., 3:])
    assert noise.abs().max() <= 0.03 + 1e-6 and (noise.abs() > 0.0299).float().mean() > 0.1
    # a N(0, 0.02) clipped at 1.5 sigma: variance 0.02^2 (1 - 2 * 1.5 * phi(1.5) / (2 Phi(1.5) - 1))
    # + 2 * 0.03^2 * (1 - Phi(1.5)), with phi(1.5) = 0.12952, Phi(1.5) = 0.93319
    want = (0.02 ** 2 * (1 - 3 * 0.12952 / (2 * 0.93319 - 1))) * (2 * 0.93319 - 1) + 2 * 0.03 ** 2 * (1 - 0.93319)
    assert abs(noise.var().item() - want) < 0.03 * want
    assert abs(noise.mean().item()) < 1e-4


def test_rotate_z_turns_normals_with_the_points():
    pts = torch.randn(2, 10, 6, generator=torch.Generator().manual_seed(0))
    out = rotate_z(pts, torch.Generator().manual_seed(1), 90)
    dots_before = (pts[..., :3] * pts[..., 3:]).sum(-1)
    torch.testing.assert_close((out[..., :3] * out[..., 3:]).sum(-1), dots_before)
    assert not torch.allclose(out[..., 3:5], pts[..., 3:5])


def test_random_sampling_draws_new_subsets_for_train_only(tmp_path):
    from pointenet.data.folder import FolderDataset
    from pointenet.data.io import write_pcd

    rng = np.random.default_rng(0)
    for split in ("train", "test"):
        for cls in ("a", "b"):
            (tmp_path / cls / split).mkdir(parents=True)
            for i in range(2):
                write_pcd(tmp_path / cls / split / f"{i}.pcd", rng.normal(size=(64, 3)).astype(np.float32))
    torch.manual_seed(0)
    train = FolderDataset(tmp_path, "train", num_points=16, sampling="random", val_fraction=0)
    test = FolderDataset(tmp_path, "test", num_points=16, sampling="random")
    first, second = train[0]["points"], train[0]["points"]
    assert not torch.equal(first, second)
    assert torch.equal(test[0]["points"], test[0]["points"])
    with pytest.raises(ValueError, match="data.sampling"):
        FolderDataset(tmp_path, "train", num_points=16, sampling="fps")


def test_eval_cli_ensemble_of_one_checkpoint_twice_scores_as_the_checkpoint(tiny_run, capsys):
    from pointenet.cli.main import main

    ckpt = str(tiny_run / "best.pt")
    scores = []
    for argv in (["--checkpoint", ckpt], ["--checkpoint", ckpt, "--checkpoint", ckpt]):
        assert main(["eval", *argv, "--voting", "2", "--vote-kinds", "scale,rotate", "--json"]) == 0
        scores.append(json.loads(capsys.readouterr().out))
    assert scores[0]["oa"] == scores[1]["oa"] and scores[1]["models"] == 2
    assert scores[0]["vote_kinds"] == ["scale", "rotate"]
