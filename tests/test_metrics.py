import torch

from pointenet.metrics import confusion_matrix, mean_class_accuracy, overall_accuracy, per_class_accuracy


def test_hand_computed_oa_macc():
    target = torch.tensor([0, 0, 0, 0, 1, 1, 2])
    pred = torch.tensor([0, 0, 0, 1, 1, 0, 2])
    cm = confusion_matrix(pred, target, 4)
    assert cm.tolist()[:3] == [[3, 1, 0, 0], [1, 1, 0, 0], [0, 0, 1, 0]]
    assert overall_accuracy(cm) == 5 / 7
    assert abs(mean_class_accuracy(cm) - (0.75 + 0.5 + 1.0) / 3) < 1e-12  # class 3 absent: skipped
    assert per_class_accuracy(cm) == [0.75, 0.5, 1.0, None]
