"""Part segmentation learns: a small segmenter trained by ``pointenet train`` on the embedded part
data scores far above predictors that ignore the points."""

import json

import torch

from pointenet.cli.main import main
from pointenet.data.synthetic_parts import SyntheticParts
from pointenet.metrics.segmentation import IoUAccumulator

POINTS, TEST_SIZE = 128, 48
# The synthetic-parts preset shrunk to train in seconds on one core (seed 0 of train.seed).
SMALL_SEG = [f"model.num_points={POINTS}", f"data.num_points={POINTS}", "model.embed_dim=12", "model.k=8",
             "model.reducers=[4,4]", "model.dim_expansion=[2,2]", "model.blocks=[1,1]",
             "model.surface_neighbours=[8,null]", "model.decoder_dims=[24,16]", "model.decoder_blocks=[1,1]",
             "data.train_size=96", "data.val_size=8", f"data.test_size={TEST_SIZE}", "train.batch_size=8",
             "train.epochs=8", "train.lr=0.01", "train.seed=0"]


def chance_mious(dataset: SyntheticParts) -> dict[str, float]:
    """Instance mIoU (PointNet++ protocol, as ``train`` reports it) of two predictors that look at
    the category only: the category's most frequent part on every point (counted on ``dataset``
    itself, so the best constant per category), and a uniformly random part of the category."""
    items = [dataset[i] for i in range(len(dataset))]
    counts = torch.bincount(torch.cat([it["seg"] for it in items]), minlength=dataset.num_parts)
    major = [max(parts, key=lambda p: int(counts[p])) for parts in dataset.parts_of_category]
    generator = torch.Generator().manual_seed(0)
    out = {}
    for name in ("most_frequent", "random"):
        acc = IoUAccumulator(dataset.parts_of_category, dataset.categories, "pointnet2")
        for it in items:
            parts = torch.tensor(dataset.parts_of_category[int(it["category"])])
            if name == "most_frequent":
                pred = torch.full_like(it["seg"], major[int(it["category"])])
            else:
                pred = parts[torch.randint(len(parts), it["seg"].shape, generator=generator)]
            acc.update(pred[None], it["seg"][None], it["category"].view(1))
        out[name] = acc.compute()["inst_miou"]
    return out


def test_part_segmenter_learns_far_above_chance(capsys, tmp_path):
    code = main(["train", "--preset", "synthetic-parts", "--out", str(tmp_path), "--no-progress", "--json", *SMALL_SEG])
    text, err = capsys.readouterr()
    assert code == 0, err
    trained = json.loads(text.strip().splitlines()[-1])["test_inst_miou"]
    chance = chance_mious(SyntheticParts("test", TEST_SIZE, POINTS, seed=0))
    assert all(0.1 < v < 0.5 for v in chance.values()), chance  # 2-3 parts per category
    # Measured: 0.835 trained (0.872 with train.seed=1) against 0.296 / 0.239 for the two predictors.
    assert trained >= 2 * max(chance.values()), (trained, chance)
