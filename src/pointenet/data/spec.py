"""``--data SPEC`` parsing: ``synthetic`` or ``folder:/path`` (more formats in later releases)."""

from __future__ import annotations

from torch.utils.data import Dataset

SPECS = ("synthetic", "folder:ROOT")


def build_dataset(spec: str, split: str, num_points: int, seed: int = 0, **options) -> Dataset:
    """Dataset for ``spec`` and ``split`` (``train``, ``val`` or ``test``).

    The returned dataset has ``classes`` and ``num_classes`` attributes and yields
    ``dict(points=[num_points, C] float32, label=int64)``.
    """
    kind, _, root = spec.partition(":")
    kind = kind.lower()
    if kind == "synthetic":
        from .synthetic import SyntheticShapes
        return SyntheticShapes(split=split, n_points=num_points, seed=seed, size=options.get(f"{split}_size"))
    if kind == "folder":
        if not root:
            raise ValueError("data spec 'folder' needs a path: folder:/path/to/root")
        from .folder import FolderDataset
        return FolderDataset(root, split=split, num_points=num_points, seed=seed)
    raise ValueError(f"unknown data spec {spec!r}; supported: {', '.join(SPECS)} "
                     "(modelnet40:, scanobjectnn:, shapenetpart: are not implemented yet)")
