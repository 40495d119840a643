"""Each op against an independent oracle (naive loops, full sorts, analytic answers)."""

import math

import numpy as np
import pytest
import torch

from pointenet.ops import (ball_query, farthest_point_sample, gather, knn, local_covariance, normal_curvature,
                           pose, spread_ball_query, three_nn_interpolate)
from pointenet.ops.fps import _has_fpsample


def naive_fps(pts: np.ndarray, n: int, start: int) -> list[int]:
    picked = [start]
    d = np.full(len(pts), np.inf)
    for _ in range(n - 1):
        d = np.minimum(d, ((pts - pts[picked[-1]]) ** 2).sum(1))
        picked.append(int(np.argmax(d)))
    return picked


@pytest.mark.parametrize("backend", ["torch", "numpy"])
@pytest.mark.parametrize("start", [0, 7])
def test_fps_matches_naive_numpy(start, backend):
    g = torch.Generator().manual_seed(0)
    xyz = torch.rand(3, 200, 3, generator=g, dtype=torch.float64)
    idx = farthest_point_sample(xyz, 50, start_idx=start, backend=backend)
    for b in range(3):
        assert idx[b].tolist() == naive_fps(xyz[b].numpy(), 50, start)


@pytest.mark.parametrize("backend", ["torch", "numpy"])
def test_fps_breaks_exact_ties_toward_the_lowest_index(backend):
    """Points of a small integer grid (float32): nearly every pick is an exact tie."""
    g = torch.Generator().manual_seed(2)
    xyz = torch.randint(0, 5, (2, 300, 3), generator=g).float()
    idx = farthest_point_sample(xyz, 60, start_idx=3, backend=backend)
    for b in range(2):
        assert idx[b].tolist() == naive_fps(xyz[b].numpy(), 60, 3)


def test_fps_auto_backend_choice():
    from pointenet.ops.fps import NUMPY_FROM_POINTS, _auto_backend

    small, large = torch.rand(4, NUMPY_FROM_POINTS // 2, 3), torch.rand(1, NUMPY_FROM_POINTS, 3)
    assert _auto_backend(small) == ("fpsample" if _has_fpsample() else "numpy")  # by cloud size, not batch
    assert _auto_backend(small[:1]) == _auto_backend(small)
    assert _auto_backend(large) == "numpy"
    assert _auto_backend(large.to(torch.bfloat16)) == "torch"
    traced = torch.jit.trace(lambda x: farthest_point_sample(x, 8), (large[:, :64],), check_trace=False)
    assert "aten::argmax" in str(traced.graph)  # recorded as torch ops, not a constant


@pytest.mark.skipif(not _has_fpsample(), reason="fpsample not installed")
def test_fps_fpsample_backend_same_contract():
    xyz = torch.rand(4, 500, 3, generator=torch.Generator().manual_seed(1))
    for start in (0, 11):
        a = farthest_point_sample(xyz, 128, start, backend="torch")
        b = farthest_point_sample(xyz, 128, start, backend="fpsample")
        assert torch.equal(a, b)


def test_fps_bad_input():
    xyz = torch.rand(1, 10, 3)
    with pytest.raises(ValueError, match="only 10 points"):
        farthest_point_sample(xyz, 11)
    with pytest.raises(ValueError, match="start_idx"):
        farthest_point_sample(xyz, 3, start_idx=10)
    bad = xyz.clone()
    bad[0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        farthest_point_sample(bad, 3)
    with pytest.raises(ValueError, match="shape"):
        farthest_point_sample(torch.rand(10, 3), 3)


@pytest.mark.parametrize("max_block", [10 ** 9, 700])
def test_knn_matches_full_sort(max_block):
    g = torch.Generator().manual_seed(2)
    q, r = torch.rand(2, 300, 3, generator=g), torch.rand(2, 500, 3, generator=g)
    d2, idx = knn(q, r, 9, max_block=max_block)
    full = ((q.unsqueeze(2) - r.unsqueeze(1)) ** 2).sum(-1)
    ref_d, ref_i = full.sort(-1)
    assert torch.equal(idx, ref_i[..., :9])
    assert torch.allclose(d2, ref_d[..., :9], atol=1e-6)


@pytest.mark.parametrize("n,k,groups", [(1000, 10, 7), (1024, 40, 4), (515, 8, 5), (300, 9, None), (300, 9, 1)])
def test_smallest_equals_stable_sort(n, k, groups):
    """Pruned (or plain) selection against a full stable sort, ties included: the same values and
    the same columns in the same order (ties go to the lower column)."""
    from pointenet.ops.knn import smallest

    g = torch.Generator().manual_seed(n)
    d = torch.randint(0, 60, (3, 50, n), generator=g).float()  # many exact ties, at the k-th place too
    d[0, 0, :] = 7.0  # a row of ties only
    d[1] = torch.rand(50, n, generator=g)
    v, cols = smallest(d, k, groups)
    ref_v, ref_cols = torch.sort(d, dim=-1, stable=True)
    assert torch.equal(v, ref_v[..., :k])
    assert torch.equal(cols, ref_cols[..., :k])


def test_break_ties_hand_cases():
    from pointenet.ops.knn import break_ties

    d = torch.tensor([[3.0, 1.0, 2.0, 1.0, 1.0], [2.0, 1.0, 1.0, 0.0, 5.0]])
    v, c = break_ties(d, torch.tensor([[1.0, 1.0, 1.0], [0.0, 1.0, 1.0]]), torch.tensor([[4, 3, 1], [3, 2, 1]]), 2)
    assert c.tolist() == [[1, 3], [3, 1]] and v.tolist() == [[1.0, 1.0], [0.0, 1.0]]
    v, c = break_ties(d[1:], torch.tensor([[0.0, 1.0, 1.0, 2.0]]), torch.tensor([[3, 2, 1, 0]]), 3)
    assert c.tolist() == [[3, 1, 2]]
    v, c = break_ties(d[1:], torch.tensor([[0.0, 1.0, 1.0, 2.0, 5.0]]), torch.tensor([[3, 2, 1, 0, 4]]), 5)
    assert c.tolist() == [[3, 1, 2, 0, 4]]  # k = N: no extra entry


def test_knn_pruned_equals_brute_force_on_large_rows():
    from pointenet.ops.knn import group_size

    assert group_size(2048, 41) > 1  # the grouped selection runs
    g = torch.Generator().manual_seed(5)
    q, r = torch.rand(2, 64, 3, generator=g), torch.rand(2, 2048, 3, generator=g)
    d2, idx = knn(q, r, 40)
    ref_d, ref_i = ((q.unsqueeze(2) - r.unsqueeze(1)) ** 2).sum(-1).sort(-1)
    assert torch.equal(idx, ref_i[..., :40])
    assert torch.allclose(d2, ref_d[..., :40], atol=1e-6)


def test_knn_chunks_bound_the_block(monkeypatch):
    import importlib

    mod = importlib.import_module("pointenet.ops.knn")

    seen = []
    real = mod.square_distance
    monkeypatch.setattr(mod, "square_distance", lambda a, b: seen.append(a.shape[0] * a.shape[1] * b.shape[1]) or real(a, b))
    q = torch.rand(1, 1000, 3)
    knn(q, q, 4, max_block=50_000)
    assert max(seen) <= 50_000 and len(seen) > 1


@pytest.mark.parametrize("batch", [1, 3])
def test_knn_traced_at_one_batch_size_runs_at_another(batch):
    """Eager kNN splits the queries into blocks sized from B N; a trace at batch 2 (blocks of 256
    of the 512 queries) must not replay its block starts with the run's block size."""
    import warnings

    g = torch.Generator().manual_seed(4)
    r2, r = torch.rand(2, 1024, 3, generator=g), torch.rand(batch, 1024, 3, generator=g)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        traced = torch.jit.trace(lambda q, p: knn(q, p, 8)[1], (r2[:, :512], r2), check_trace=False)
    idx = traced(r[:, :512], r)
    brute = ((r[:, :512].unsqueeze(2) - r.unsqueeze(1)) ** 2).sum(-1).argsort(-1)[..., :8]
    assert idx.shape == (batch, 512, 8) and torch.equal(idx, brute)


def test_knn_large_cloud_runs_in_blocks():
    xyz = torch.rand(1, 16384, 3, generator=torch.Generator().manual_seed(3))
    d2, idx = knn(xyz[:, :64], xyz, 4, max_block=1 << 20)
    assert torch.equal(idx[0, :, 0], torch.arange(64))  # each point is its own nearest neighbour
    assert (d2[..., 0] < 1e-6).all()


def test_gather_matches_indexing():
    x = torch.arange(2 * 5 * 3.0).reshape(2, 5, 3)
    idx = torch.tensor([[[4, 0], [1, 1]], [[2, 3], [0, 4]]])
    out = gather(x, idx)
    for b in range(2):
        assert torch.equal(out[b], x[b][idx[b]])


def test_jacobi_eigh_matches_lapack():
    from pointenet.ops import sym3_eigh

    g = torch.Generator().manual_seed(7)
    a = torch.randn(500, 3, 3, generator=g, dtype=torch.float64)
    m = a @ a.transpose(1, 2)
    mask = torch.tensor([1.0, 1.0, 0.0], dtype=torch.float64)
    m[:50] = m[:50] * mask.view(1, 3, 1) * mask  # rank 2
    vals, vecs = sym3_eigh(m)
    ref_vals, ref_vecs = torch.linalg.eigh(m)
    assert torch.allclose(vals, ref_vals, atol=1e-9)
    assert torch.allclose(vecs @ torch.diag_embed(vals) @ vecs.transpose(1, 2), m, atol=1e-9)
    assert torch.allclose((vecs * ref_vecs).sum(1).abs(), torch.ones(500, 3, dtype=torch.float64), atol=1e-6)  # same axes up to sign


def test_jacobi_eigh_matches_lapack_on_random_symmetric():
    from pointenet.ops import sym3_eigh

    g = torch.Generator().manual_seed(11)
    a = torch.randn(2000, 3, 3, generator=g, dtype=torch.float64)
    m = a + a.transpose(1, 2)  # indefinite
    vals, vecs = sym3_eigh(m)
    ref_vals, ref_vecs = torch.linalg.eigh(m)
    assert torch.allclose(vals, ref_vals, rtol=0, atol=1e-10)
    sep = (ref_vals[:, 1:] - ref_vals[:, :-1]).amin(1) > 1e-2  # eigenvectors unique up to sign
    assert sep.sum() > 1900
    sign = (vecs * ref_vecs).sum(1, keepdim=True).sign()
    assert torch.allclose(vecs[sep] * sign[sep], ref_vecs[sep], rtol=0, atol=1e-10)


def test_jacobi_early_stop_equals_every_sweep(monkeypatch):
    # covariances of noisy planes, lines and blobs (the normals' inputs), and indefinite matrices
    from pointenet.ops import geometry

    g = torch.Generator().manual_seed(3)
    pts = torch.randn(300, 24, 3, generator=g, dtype=torch.float64) * torch.rand(300, 1, 3, generator=g, dtype=torch.float64)
    a = torch.randn(300, 3, 3, generator=g, dtype=torch.float64)
    m = torch.cat([geometry.local_covariance(pts), a + a.transpose(1, 2)])
    calls = []
    converged = geometry._converged
    monkeypatch.setattr(geometry, "_converged", lambda *args: calls.append(1) or converged(*args))
    vals, vecs = geometry.sym3_eigh(m)
    assert len(calls) < geometry.JACOBI_SWEEPS - 3  # stopped before the last sweep
    monkeypatch.setattr(geometry, "_converged", lambda *args: False)
    full_vals, full_vecs = geometry.sym3_eigh(m)
    assert torch.allclose(vals, full_vals, rtol=0, atol=1e-14)
    sign = (vecs * full_vecs).sum(1, keepdim=True).sign()
    assert torch.allclose(vecs * sign, full_vecs, rtol=0, atol=1e-12)


def test_jacobi_eigh_degenerate_matrices():
    from pointenet.ops import sym3_eigh

    m = torch.stack([torch.zeros(3, 3), torch.eye(3), torch.diag(torch.tensor([2.0, 1.0, 2.0])),
                     torch.full((3, 3), 1.0), torch.tensor([[1.0, -1, 0], [-1, 1, 0], [0, 0, 0]])]).double()
    vals, vecs = sym3_eigh(m)
    assert torch.isfinite(vals).all() and torch.isfinite(vecs).all()
    assert torch.allclose(vals, torch.linalg.eigh(m)[0], rtol=0, atol=1e-12)
    assert torch.allclose(vecs.transpose(1, 2) @ vecs, torch.eye(3, dtype=m.dtype).expand_as(m), atol=1e-12)
    assert torch.allclose(vecs @ torch.diag_embed(vals) @ vecs.transpose(1, 2), m, atol=1e-12)


def test_covariance_matches_eq5():
    p = torch.rand(4, 10, 3, dtype=torch.float64)
    mean = p.mean(1, keepdim=True)
    eq5 = p.transpose(1, 2) @ p / 10 - mean.transpose(1, 2) @ mean
    assert torch.allclose(local_covariance(p), eq5, atol=1e-12)


def test_normal_of_noisy_plane_within_two_degrees():
    g = torch.Generator().manual_seed(4)
    n_true = torch.tensor([1.0, 2.0, 2.0]) / 3
    u = torch.tensor([2.0, -1.0, 0.0]) / math.sqrt(5)
    v = torch.linalg.cross(n_true, u)
    a, b = torch.rand(50, 32, 1, generator=g) * 2 - 1, torch.rand(50, 32, 1, generator=g) * 2 - 1
    pts = a * u + b * v + 0.005 * torch.randn(50, 32, 1, generator=g) * n_true
    normal, curv = normal_curvature(pts)
    angle = torch.rad2deg(torch.arccos((normal @ n_true).abs().clamp(max=1)))
    assert angle.max() < 2.0
    assert torch.allclose(normal.norm(dim=-1), torch.ones(50))
    assert torch.allclose(curv.sum(-1), torch.ones(50))


def test_curvature_plane_below_sphere():
    # Theory: a flat patch has no spread along its normal (c3 = 0); on a sphere of radius 1 the
    # spread along the normal grows with the patch's angular size, up to c3 ~ 1/3 for the whole
    # sphere.
    g = torch.Generator().manual_seed(5)
    plane = torch.cat([torch.rand(20, 40, 2, generator=g), torch.zeros(20, 40, 1)], -1)
    sphere = torch.nn.functional.normalize(torch.randn(20, 400, 3, generator=g), dim=-1)
    cloud = torch.nn.functional.normalize(torch.randn(40000, 3, generator=g), dim=-1)
    caps = [cloud[cloud[:, 2] > h][:800].reshape(20, 40, 3) for h in (0.9, 0.5)]
    c3 = [normal_curvature(p)[1][:, 2] for p in (plane, *caps, sphere)]
    assert (c3[0] < 1e-6).all()
    assert (c3[0] < c3[1]).all() and (c3[1] < c3[2]).all() and c3[2].mean() < c3[3].mean()
    assert (c3[3] > 0.15).all()
    _, c_plane = normal_curvature(plane)
    assert (c_plane[:, 0] >= c_plane[:, 1]).all() and (c_plane[:, 1] >= c_plane[:, 2]).all()


@pytest.mark.parametrize("kind", ["duplicate", "collinear", "coplanar", "single"])
def test_geometry_degenerate_is_finite(kind):
    if kind == "duplicate":
        p = torch.ones(3, 16, 3)
    elif kind == "collinear":
        p = torch.linspace(0, 1, 16).view(1, 16, 1) * torch.tensor([1.0, 2.0, 3.0])
    elif kind == "coplanar":
        p = torch.cat([torch.rand(2, 16, 2), torch.full((2, 16, 1), 5.0)], -1)
    else:
        p = torch.rand(2, 1, 3)
    normal, curv = normal_curvature(p)
    assert torch.isfinite(normal).all() and torch.isfinite(curv).all()
    assert torch.allclose(normal.norm(dim=-1), torch.ones(normal.shape[:-1]))
    assert torch.allclose(curv.sum(-1), torch.ones(curv.shape[:-1]))
    if kind == "duplicate":
        assert torch.allclose(curv, torch.full_like(curv, 1 / 3))
    if kind == "coplanar":
        assert torch.allclose(normal, torch.tensor([0.0, 0.0, 1.0]).expand_as(normal), atol=1e-5)


def test_pose_matches_formula():
    x = torch.rand(2, 5, 3, dtype=torch.float64)
    out_dim, alpha, beta = 12, 1000.0, 100.0
    out = pose(x, out_dim, alpha, beta)
    F = out_dim // 6
    for d in range(3):
        for m in range(F):
            arg = beta * x[..., d] / alpha ** (m / F)
            assert torch.allclose(out[..., d * 2 * F + m], torch.sin(arg))
            assert torch.allclose(out[..., d * 2 * F + F + m], torch.cos(arg))
    with pytest.raises(ValueError, match="multiple"):
        pose(x, 10)


def test_interpolation_exact_on_known_points_and_hand_case():
    g = torch.Generator().manual_seed(6)
    src = torch.rand(2, 20, 3, generator=g, dtype=torch.float64)
    feat = torch.rand(2, 20, 5, generator=g, dtype=torch.float64)
    assert torch.allclose(three_nn_interpolate(src, src, feat), feat, atol=1e-6)
    # one query at distances 1, 2, 3 (squared 1, 4, 9) from three sources
    src = torch.tensor([[[1.0, 0, 0], [0, 2.0, 0], [0, 0, 3.0], [10.0, 10, 10]]], dtype=torch.float64)
    feat = torch.tensor([[[1.0], [2.0], [3.0], [100.0]]], dtype=torch.float64)
    w = torch.tensor([1.0, 1 / 4, 1 / 9])
    expected = (w * torch.tensor([1.0, 2.0, 3.0])).sum() / w.sum()
    out = three_nn_interpolate(torch.zeros(1, 1, 3, dtype=torch.float64), src, feat)
    assert torch.allclose(out.flatten(), expected.double(), atol=1e-6)


def test_pose_difference_is_pose_of_the_offsets():
    """Angle addition from per-point tables equals PosE of the offsets computed in float64 (and
    is closer to it than float32 PosE of float32 offsets)."""
    from pointenet.ops import pose_difference, pose_table
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 300, 3, generator=g) * 8 - 4
    idx = torch.randint(0, 300, (2, 20, 9), generator=g)
    ctr = torch.randint(0, 300, (2, 20), generator=g)
    exact = pose(gather(x.double(), idx) - gather(x.double(), ctr).unsqueeze(-2), 72, 1000.0, 100.0)
    table = pose_table(x, 72, 1000.0, 100.0)
    assert table.dtype == torch.float32 and table.shape == (2, 300, 144)
    t_nbr, t_ctr = gather(table, idx), gather(table, ctr).unsqueeze(-2)
    got = pose_difference(t_nbr, t_ctr)
    assert (got.double() - exact).abs().max() < 1e-6
    in_place = pose_difference(t_nbr, t_ctr, out=t_nbr[..., :72])
    assert torch.equal(in_place, t_nbr[..., :72]) and (in_place.double() - exact).abs().max() < 1e-6
    direct = pose(gather(x, idx) - gather(x, ctr).unsqueeze(-2), 72, 1000.0, 100.0)
    assert (got.double() - exact).abs().max() < (direct.double() - exact).abs().max()


@pytest.mark.parametrize("backend", ["torch", "auto"])
def test_fps_of_an_fps_sample_is_its_prefix(backend):
    """What MGE's later stages rely on: FPS again over an FPS sample (in pick order) picks its
    first points, here with duplicated points (ties) in the cloud as well."""
    from pointenet.nn.mge import _fps_prefix

    g = torch.Generator().manual_seed(11)
    xyz = torch.rand(3, 400, 3, generator=g)
    xyz[:, 200:260] = xyz[:, 100:160]  # duplicates
    first = gather(xyz, farthest_point_sample(xyz, 300, backend=backend))  # more picks than distinct far points need
    for n in (150, 37, 1):
        assert torch.equal(farthest_point_sample(first, n, backend=backend), _fps_prefix(first, n))


def _line(n: int = 100):
    """``n`` points on the x axis at 0, 1, ..., n-1 (shuffled) and a centre at the origin: the
    i-th nearest neighbour is the point at x = i."""
    perm = torch.randperm(n, generator=torch.Generator().manual_seed(0))
    xyz = torch.zeros(1, n, 3)
    xyz[0, :, 0] = perm.float()
    d2, idx = knn(torch.zeros(1, 1, 3), xyz, n)
    return xyz, d2, idx


def test_ball_query_keeps_the_nearest_within_the_radius_and_pads_with_the_first():
    xyz, d2, idx = _line()
    x = lambda nbr: xyz[0, nbr[0, 0], 0].tolist()           # noqa: E731
    assert x(ball_query(d2, idx, 50.5, 4)) == [0, 1, 2, 3]
    assert x(ball_query(d2, idx, 1.5, 4)) == [0, 1, 0, 0]


def test_spread_ball_query_hand_computed_ranks():
    """51 points within the radius (x = 0 .. 50), k = 4: ranks 0, 12, 25, 38 (floor(j 51 / 4));
    only the first P neighbours count (P = 20: ranks 0, 5, 10, 15); none within the radius: the
    nearest, k times."""
    xyz, d2, idx = _line()
    x = lambda nbr: xyz[0, nbr[0, 0], 0].tolist()           # noqa: E731
    assert x(spread_ball_query(d2, idx, 50.5, 4)) == [0, 12, 25, 38]
    assert x(spread_ball_query(d2[..., :20], idx[..., :20], 50.5, 4)) == [0, 5, 10, 15]
    assert x(spread_ball_query(d2 + 10.0, idx, 1.0, 3)) == [0, 0, 0]
    with pytest.raises(ValueError, match="at least k"):
        spread_ball_query(d2[..., :3], idx[..., :3], 50.5, 4)


def test_spread_ball_query_equals_ball_query_as_a_set_when_the_ball_holds_at_most_k():
    """Random clouds: within the radius, every pick; where the ball holds c <= k points, the set of
    picks is ball query's (so max-pooled groups agree); where it holds more, the picks reach
    farther than the k nearest."""
    g = torch.Generator().manual_seed(5)
    xyz, centres = torch.rand(2, 300, 3, generator=g) * 4, torch.rand(2, 16, 3, generator=g) * 4
    d2, idx = knn(centres, xyz, 64)
    for r in (0.3, 0.6, 1.5):
        near, spread = ball_query(d2, idx, r, 8), spread_ball_query(d2, idx, r, 8)
        count = (d2 <= r * r).sum(-1)
        dist = (gather(xyz, spread.flatten(1)).view(2, 16, 8, 3) - centres[:, :, None]).norm(dim=-1)
        assert bool(((dist <= r + 1e-6) | (count[..., None] == 0)).all())
        for b in range(2):
            for s in range(16):
                if count[b, s] <= 8:
                    assert set(spread[b, s].tolist()) == set(near[b, s].tolist())
                else:
                    assert dist[b, s].max() > d2[b, s, 7].sqrt() - 1e-6
