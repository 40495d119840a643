"""Every parameter of every preset and plug-in mode lives in a module without submodules, so that
OpenPCDet's ``adam_onecycle`` optimizer (which collects parameters from leaf modules only) trains
all of them; MAA's alpha / beta sit in a leaf :class:`~pointenet.nn.maa.BranchWeights`, and state
dicts with the keys directly under the MAA (checkpoints written before it) still load."""

from importlib import resources

import pytest
import torch
from torch import nn

from pointenet.engine.checkpoint import shipped_models
from pointenet.models.registry import create_model, list_presets
from pointenet.models.scene import MODES, SCENE_SIZES, PointeNetPlugin
from pointenet.nn.maa import MAA, make_tail


def leaf_modules(m: nn.Module) -> list[nn.Module]:
    """OpenPCDet's ``flatten_model``: a module without children, else its children's leaves."""
    kids = list(m.children())
    return [leaf for k in kids for leaf in leaf_modules(k)] if kids else [m]


def adam_onecycle_parameters(model: nn.Module) -> set[int]:
    """Ids of the parameters OpenPCDet's ``build_optimizer`` hands to Adam for ``adam_onecycle``:
    the trainable parameters of the leaf modules (grouped into BN / other, which keeps the union)."""
    return {id(p) for leaf in leaf_modules(model) for p in leaf.parameters() if p.requires_grad}


def missed(model: nn.Module) -> list[str]:
    got = adam_onecycle_parameters(model)
    return [n for n, p in model.named_parameters() if p.requires_grad and id(p) not in got]


@pytest.mark.parametrize("preset", list_presets())
def test_every_preset_parameter_is_in_a_leaf_module(preset):
    torch.manual_seed(0)
    assert missed(create_model(preset=preset)) == []


@pytest.mark.parametrize("size", sorted(SCENE_SIZES))
@pytest.mark.parametrize("mode", MODES)
def test_every_plugin_parameter_is_in_a_leaf_module(mode, size):
    torch.manual_seed(0)
    plugin = PointeNetPlugin(mode=mode, size=size)
    assert sum(isinstance(m, MAA) for m in plugin.modules()) > 0
    assert missed(plugin) == []


def test_alpha_beta_read_through_the_leaf():
    m = MAA(6, 3, "linear")
    assert m.alpha is m.weights.alpha and m.beta is m.weights.beta
    assert list(m.weights.children()) == []
    assert [n for n, _ in m.named_parameters()][:2] == ["weights.alpha", "weights.beta"]
    with pytest.raises(KeyError):          # no second, shadowing alpha on the MAA itself
        m.alpha = nn.Parameter(torch.zeros(3, 6))


@torch.no_grad()
def test_maa_at_random_values_matches_eq7_in_float64():
    torch.manual_seed(0)
    m = MAA(5, 3, "linear").double().eval()
    for t in (m.alpha, m.beta, m.tail.bn.running_mean, m.tail.bn.weight, m.tail.bn.bias):
        t.copy_(torch.randn_like(t))
    m.tail.bn.running_var.uniform_(0.5, 2.0)
    f = [torch.randn(2, 7, 5, dtype=torch.float64) for _ in range(3)]
    want = m.tail(sum(m.weights.alpha[i] * f[i] + m.weights.beta[i] for i in range(3)))
    assert torch.allclose(m(f), want, rtol=0, atol=1e-12)
    swapped = m.tail(sum(m.weights.alpha[2 - i] * f[i] + m.weights.beta[i] for i in range(3)))
    assert (swapped - want).abs().max() > 1e-2   # the check can see a branch mix-up


# ------------------------------------------------------------------------------- state dicts


class OldMAA(nn.Module):
    """The layout MAA had when the shipped weights were written: alpha / beta held next to the tail."""

    def __init__(self, dim: int, n_branches: int, tail: str):
        super().__init__()
        self.alpha = nn.Parameter(torch.ones(n_branches, dim))
        self.beta = nn.Parameter(torch.zeros(n_branches, dim))
        self.tail = make_tail(dim, tail)

    def forward(self, branches):
        return self.tail(sum(a * f + b for a, b, f in zip(self.alpha, self.beta, branches)))


def shipped_modelnet10() -> dict:
    """The shipped modelnet10 weights as a checkpoint of the old layout holds them (alpha / beta
    keys directly under each MAA, listed before its tail), trained values throughout."""
    if "modelnet10" not in shipped_models():
        pytest.skip("no shipped modelnet10 weights in this checkout")
    with resources.as_file(resources.files("pointenet") / "weights" / "modelnet10.pt") as path:
        sd = torch.load(path, map_location="cpu", weights_only=False)["model"]
    old = old_layout(create_model(preset="modelnet10"), "linear")
    old.load_state_dict({k.replace("aggregate.weights.", "aggregate."): v for k, v in sd.items()}, strict=True)
    return old.state_dict()


def old_layout(model: nn.Module, tail: str) -> nn.Module:
    """``model`` with every MAA replaced by :class:`OldMAA` of the same shape."""
    for stage in model.encoder.stages:
        if isinstance(stage.aggregate, MAA):
            n, dim = stage.aggregate.alpha.shape
            stage.aggregate = OldMAA(dim, n, tail)
    return model


@torch.no_grad()
def test_shipped_weights_load_strictly_and_predict_as_in_the_old_layout():
    sd = shipped_modelnet10()
    old_keys = [k for k in sd if k.endswith(("aggregate.alpha", "aggregate.beta"))]
    assert len(old_keys) == 4
    model = create_model(preset="modelnet10")
    model.load_state_dict(sd, strict=True)
    for k in old_keys:
        assert torch.equal(model.get_parameter(k.replace("aggregate.", "aggregate.weights.")), sd[k])
    oracle = old_layout(create_model(preset="modelnet10"), "linear")
    oracle.load_state_dict(sd, strict=True)
    model.eval()
    oracle.eval()
    g = torch.Generator().manual_seed(0)
    x = torch.rand(2, 512, 3, generator=g) * 2 - 1
    want = oracle(x)
    assert torch.allclose(model(x), want, rtol=0, atol=1e-5 * want.abs().max())
    for k in old_keys:                     # the trained alpha matter: reset, the outputs move
        if k.endswith("alpha"):
            model.get_parameter(k.replace("aggregate.", "aggregate.weights.")).fill_(1.0)
    assert (model(x) - want).abs().max() > 1e-2 * want.abs().max()


def test_new_state_dict_round_trips_and_keeps_the_parameter_order():
    sd = shipped_modelnet10()
    model = create_model(preset="modelnet10")
    model.load_state_dict(sd)
    new = model.state_dict()
    assert not any(k.endswith(("aggregate.alpha", "aggregate.beta")) for k in new)
    fresh = create_model(preset="modelnet10")
    fresh.load_state_dict(new, strict=True)
    assert all(torch.equal(v, fresh.state_dict()[k]) for k, v in new.items())
    # optimizer states index parameters by position: old and new layouts list them in one order
    names = [n.replace("aggregate.weights.", "aggregate.") for n, _ in model.named_parameters()]
    assert names == [k for k in sd if k in set(names)]
