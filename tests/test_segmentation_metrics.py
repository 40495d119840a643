"""Hand-computed cases for the part-segmentation metrics (pointenet.metrics.segmentation)."""

import pytest
import torch

from pointenet.metrics.segmentation import IoUAccumulator, restrict_to_category, shape_ious


def t(*values):
    return torch.tensor(values, dtype=torch.long)


def test_target_and_prediction_use_different_parts():
    # A 3-part category {0, 1, 2}; the target uses {0, 1}, the prediction {0, 2}.
    #   target = 0 0 1 1, pred = 0 0 0 2
    #   part 0: I = |{0, 1}| = 2, U = |{0, 1, 2}| = 3 -> 2/3
    #   part 1: I = 0, U = |{2, 3}| = 2              -> 0
    #   part 2: I = 0, U = |{3}| = 1                 -> 0  (absent from the target)
    # pointnet2: (2/3 + 0 + 0) / 3 = 2/9; release skips part 2: (2/3 + 0) / 2 = 1/3.
    target, pred = t(0, 0, 1, 1), t(0, 0, 0, 2)
    assert shape_ious(pred, target, [0, 1, 2]) == pytest.approx(2 / 9)
    assert shape_ious(pred, target, [0, 1, 2], protocol="pointnet2") == pytest.approx(2 / 9)
    assert shape_ious(pred, target, [0, 1, 2], protocol="release") == pytest.approx(1 / 3)


def test_part_absent_from_both():
    # target = 0 0 1 1, pred = 0 1 1 1, parts {0, 1, 2}:
    #   part 0: I = 1, U = 2 -> 1/2;  part 1: I = 2, U = 3 -> 2/3;  part 2: absent from both.
    # pointnet2 counts part 2 as 1: (1/2 + 2/3 + 1) / 3 = 13/18; release skips it: (1/2 + 2/3) / 2 = 7/12.
    target, pred = t(0, 0, 1, 1), t(0, 1, 1, 1)
    assert shape_ious(pred, target, [0, 1, 2]) == pytest.approx(13 / 18)
    assert shape_ious(pred, target, [0, 1, 2], protocol="release") == pytest.approx(7 / 12)


def test_global_part_ids_and_perfect_prediction():
    # Chair-like category with global ids 12..15; points predicted as another category's part (3)
    # count against the target's parts. target = 12 12 13 14, pred = 12 3 13 14:
    #   12: I = 1, U = 2 -> 1/2;  13: 1;  14: 1;  15: absent from both (1 / skipped).
    target, pred = t(12, 12, 13, 14), t(12, 3, 13, 14)
    assert shape_ious(pred, target, [12, 13, 14, 15]) == pytest.approx((0.5 + 1 + 1 + 1) / 4)
    assert shape_ious(pred, target, [12, 13, 14, 15], protocol="release") == pytest.approx(2.5 / 3)
    for protocol in ("pointnet2", "release"):
        assert shape_ious(target, target, [12, 13, 14, 15], protocol) == 1.0


def test_shape_ious_errors():
    with pytest.raises(ValueError, match="protocol"):
        shape_ious(t(0), t(0), [0, 1], protocol="mean")
    with pytest.raises(ValueError, match="none of"):  # release: no part of the category in the target
        shape_ious(t(0, 0), t(5, 5), [0, 1], protocol="release")
    # pointnet2, pred = 0 0, target = 5 5: part 0: I = 0, U = 2 -> 0; part 1 absent from both -> 1.
    assert shape_ious(t(0, 0), t(5, 5), [0, 1]) == pytest.approx(0.5)
    with pytest.raises(ValueError, match=r"\[N\]"):
        shape_ious(t(0, 0)[None], t(0, 0)[None], [0, 1])


# A hand-made evaluation: category "A" has parts {0, 1}, "B" parts {2, 3, 4}, "C" {5} (no shapes).
PARTS = [[0, 1], [2, 3, 4], [5]]
#  shape 1 (A): target 0 0 1 1, pred 0 0 1 1 -> 1 (both protocols), 4 of 4 points correct
#  shape 2 (A): target 0 0 1 1, pred 0 1 1 1 -> part 0: 1/2, part 1: 2/3 -> 7/12 (both), 3 correct
#  shape 3 (B): target 2 2 3 3, pred 2 2 2 3 -> part 2: I 2, U 3 -> 2/3; part 3: I 1, U 2 -> 1/2;
#               part 4 absent from both -> pointnet2 (2/3 + 1/2 + 1) / 3 = 13/18, release 7/12; 3 correct
SHAPES = [(t(0, 0, 1, 1), t(0, 0, 1, 1), 0), (t(0, 1, 1, 1), t(0, 0, 1, 1), 0),
          (t(2, 2, 2, 3), t(2, 2, 3, 3), 1)]
EXPECTED = {
    # inst = mean over the 3 shapes; cls = mean over A and B of their shapes' mean (C has none).
    "pointnet2": dict(A=(1 + 7 / 12) / 2, B=13 / 18, inst=(1 + 7 / 12 + 13 / 18) / 3),
    "release": dict(A=(1 + 7 / 12) / 2, B=7 / 12, inst=(1 + 7 / 12 + 7 / 12) / 3),
}


@pytest.mark.parametrize("protocol", ["pointnet2", "release"])
def test_accumulator_instance_vs_class_miou(protocol):
    acc = IoUAccumulator(PARTS, ["A", "B", "C"], protocol=protocol)
    batches = [[SHAPES[0], SHAPES[2]], [SHAPES[1]]]  # accumulates over batches
    for batch in batches:
        pred, target, cat = zip(*batch)
        acc.update(torch.stack(pred), torch.stack(target), torch.tensor(cat))
    out, exp = acc.compute(), EXPECTED[protocol]
    assert out["per_category"] == pytest.approx({"A": exp["A"], "B": exp["B"]})  # C: no shapes, left out
    assert out["inst_miou"] == pytest.approx(exp["inst"])
    assert out["cls_miou"] == pytest.approx((exp["A"] + exp["B"]) / 2)
    assert out["inst_miou"] != pytest.approx(out["cls_miou"])
    assert out["accuracy"] == pytest.approx(10 / 12)
    per_shape = [shape_ious(pred, target, PARTS[cat], protocol) for pred, target, cat in SHAPES]
    assert per_shape == pytest.approx([1.0, 7 / 12, exp["B"]])


def test_accumulator_reset_empty_and_errors():
    acc = IoUAccumulator(PARTS)
    assert acc.compute() == {"inst_miou": 0.0, "cls_miou": 0.0, "per_category": {}, "accuracy": 0.0}
    acc.update(t(0, 1)[None], t(0, 1)[None], t(0))
    assert acc.compute()["per_category"] == {"0": 1.0}  # default names are the category ids
    acc.reset()
    assert acc.compute()["inst_miou"] == 0.0
    with pytest.raises(ValueError, match="category"):
        acc.update(t(0, 1)[None], t(0, 1)[None], t(3))
    with pytest.raises(ValueError, match="names"):
        IoUAccumulator(PARTS, ["A", "B"])
    with pytest.raises(ValueError, match="protocol"):
        IoUAccumulator(PARTS, protocol="x")


def test_restrict_to_category_never_predicts_another_category():
    parts = [[0, 1], [2, 3, 4]]
    logits = torch.zeros(2, 3, 5)
    logits[:, :, 4] = 100.0  # another category's part has the highest logit for shape 0
    logits[0, :, 1] = 1.0  # shape 0 (category 0): part 1 wins among {0, 1}
    logits[1, :, 0] = 50.0  # shape 1 (category 1): part 0 is not its part; part 4 wins
    logits[1, 2, 3] = 200.0
    pred = restrict_to_category(logits, t(0, 1), parts)
    assert pred.dtype == torch.long and pred.shape == (2, 3)
    assert pred.tolist() == [[1, 1, 1], [4, 4, 3]]
    logits[0, 0, :] = float("nan")  # the other parts' logits are irrelevant, whatever they hold
    logits[0, 0, :2] = torch.tensor([2.0, 1.0])
    logits[0, 0, 2:] = float("inf")
    assert restrict_to_category(logits, t(0, 1), parts)[0, 0] == 0


def test_restrict_to_category_matches_brute_force():
    gen = torch.Generator().manual_seed(0)
    parts = [[0, 1, 2, 3], [4, 5], [6, 7, 8]]
    logits = torch.randn(6, 50, 9, generator=gen)
    cat = t(0, 1, 2, 2, 1, 0)
    pred = restrict_to_category(logits, cat, parts)
    for b in range(6):
        own = torch.tensor(parts[cat[b]])
        assert torch.equal(pred[b], own[logits[b][:, own].argmax(-1)])
