"""``pointenet.models.load_pretrained``: the shipped weights as an eval-ready model with its labels."""

import numpy as np
import pytest
import torch

from pointenet.data.synthetic import make_sample
from pointenet.data.transforms import normalize_unit_sphere
from pointenet.engine.checkpoint import open_model, shipped_models
from pointenet.models import list_pretrained, load_pretrained


def _clouds(n: int, points: int) -> torch.Tensor:
    """``[n, points, 3]`` generated shapes, normalised as the readers normalise files."""
    return torch.from_numpy(np.stack([normalize_unit_sphere(make_sample(i, "test", points)[0]) for i in range(n)]))


@pytest.mark.skipif("modelnet10" not in shipped_models(), reason="no shipped modelnet10 weights in this checkout")
def test_load_pretrained_matches_open_model_and_carries_its_classes():
    model = load_pretrained("modelnet10")
    reference, ckpt, _ = open_model(None, "modelnet10")
    assert not any(m.training for m in model.modules())
    assert model.classes == ckpt["classes"] and len(model.classes) == model.num_classes == 10
    assert model.task == ckpt["task"] == "classification"
    x = _clouds(6, model.num_points)
    with torch.no_grad():
        logits, expected = model(x), reference(x)
    assert torch.equal(logits, expected)
    assert len(set(logits.argmax(-1).tolist())) > 1  # the inputs tell the shapes apart
    assert model.classes[int(logits[0].argmax())] in ckpt["classes"]


def test_load_pretrained_names_the_available_models():
    assert list_pretrained() == shipped_models()
    with pytest.raises(ValueError, match="no pretrained model 'modelnet11'; available: " + ", ".join(shipped_models())):
        load_pretrained("modelnet11")


@pytest.mark.skipif("modelnet10" not in shipped_models(), reason="no shipped modelnet10 weights in this checkout")
def test_load_pretrained_refuses_model_arguments():
    with pytest.raises(ValueError, match="takes no model arguments .got num_classes"):
        load_pretrained("modelnet10", num_classes=5)

