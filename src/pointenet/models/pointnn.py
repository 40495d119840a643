"""Point-NN (Zhang et al., CVPR 2023): the training-free baseline built from the same ops.

No learnable parameters: PosE raw-point embedding, stages of FPS -> kNN -> PosE-weighted
grouping (neighbour features and offsets normalised relative to the centre) -> max + mean
pooling -> GELU, then similarity-based label integration over a feature memory built from the
training set. ``gamma``, the sharpness of the similarity, is chosen on the validation split when
the config gives ``train.gamma_grid`` (Point-NN searches it per data set).
"""

from __future__ import annotations

import torch
from torch import nn

from ..nn import max_mean_pool, normalise_offsets
from ..ops import farthest_point_sample, gather, knn, pose
from .inputs import check_input
from .registry import register_model


@register_model("point-nn", task="classification")
class PointNN(nn.Module):
    """Non-parametric classifier.

    ``encode(points [B, N, 3]) -> [B, D]`` with ``D = embed_dim * 2**num_stages``;
    ``memorize(features [M, D], labels [M])`` stores the training memory;
    ``forward(points) -> [B, num_classes]`` label-integration scores
    ``exp(-gamma (1 - cos(f, f_m))) @ onehot(labels_m)`` (per row up to a positive factor).
    """

    def __init__(self, num_classes: int = 40, num_points: int = 1024, embed_dim: int = 72,
                 num_stages: int = 4, k: int = 90, alpha: float = 1000.0, beta: float = 100.0,
                 gamma: float = 100.0, input_features: tuple[str, ...] = ("xyz",)):
        super().__init__()
        self.num_classes, self.num_points, self.input_features = num_classes, num_points, list(input_features)
        self.embed_dim, self.num_stages, self.k = embed_dim, num_stages, k
        self.alpha, self.beta, self.gamma = alpha, beta, gamma
        self.register_buffer("memory", torch.zeros(0, embed_dim * 2 ** num_stages))
        self.register_buffer("memory_labels", torch.zeros(0, dtype=torch.long))

    def min_points(self) -> int:
        return self.k * 2 ** (self.num_stages - 1)

    def encode(self, points: torch.Tensor) -> torch.Tensor:
        check_input(points, self.min_points())
        xyz = points[..., :3]
        f = pose(xyz, self.embed_dim, self.alpha, self.beta)
        for _ in range(self.num_stages):
            ctr = farthest_point_sample(xyz, xyz.shape[1] // 2)
            ctr_xyz = gather(xyz, ctr)
            _, nbr = knn(ctr_xyz, xyz, self.k)
            nbr_f, ctr_f = gather(f, nbr), gather(f, ctr).unsqueeze(-2)
            # neighbour features relative to the centre's, scaled by their std (as for the offsets)
            x = torch.cat([normalise_offsets(nbr_f - ctr_f), ctr_f.expand_as(nbr_f)], -1)
            w = pose(normalise_offsets(gather(xyz, nbr) - ctr_xyz.unsqueeze(-2)), x.shape[-1],
                     self.alpha, self.beta)
            f, xyz = nn.functional.gelu(max_mean_pool((x + w) * w)), ctr_xyz
        return max_mean_pool(f, dim=1)

    def memorize(self, features: torch.Tensor, labels: torch.Tensor) -> None:
        if features.dim() != 2 or features.shape[0] != labels.shape[0]:
            raise ValueError("memorize expects features [M, D] and labels [M]")
        self.memory = nn.functional.normalize(features.float(), dim=-1)
        self.memory_labels = labels.long()

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for name in ("memory", "memory_labels"):  # the memory's size is that of the stored one
            if prefix + name in state_dict:
                setattr(self, name, torch.empty_like(state_dict[prefix + name]))
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        return self.integrate(self.encode(points))

    def integrate(self, features: torch.Tensor, gamma: float | None = None) -> torch.Tensor:
        """Label integration ``[B, D] -> [B, num_classes]`` over the memory, with ``gamma`` (default:
        the model's): ``exp(-gamma (1 - cos)) @ onehot``, each row divided by its largest affinity
        (the same ranking, and no underflow to all zeros for a large ``gamma``)."""
        if self.memory.shape[0] == 0:
            raise ValueError("Point-NN has an empty feature memory: call memorize() on training features")
        f = nn.functional.normalize(features, dim=-1)
        g = self.gamma if gamma is None else gamma
        sim = f @ self.memory.T
        affinity = torch.exp(g * (sim - sim.amax(-1, keepdim=True)))
        onehot = nn.functional.one_hot(self.memory_labels, self.num_classes).to(f.dtype)
        return affinity @ onehot

    def select_gamma(self, features: torch.Tensor, labels: torch.Tensor, grid) -> float:
        """Set ``gamma`` to the value of ``grid`` with the best accuracy on held-out ``features
        [M, D]`` / ``labels [M]`` (the first such value on ties, as Point-NN searches it); return it."""
        accs = [float((self.integrate(features, float(g)).argmax(-1) == labels).float().mean()) for g in grid]
        self.gamma = float(grid[max(range(len(accs)), key=accs.__getitem__)])
        return self.gamma
