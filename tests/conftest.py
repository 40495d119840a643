from pathlib import Path

import pytest
import torch

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"

torch.set_num_threads(max(1, min(2, torch.get_num_threads())))


@pytest.fixture(scope="session")
def modelnet10() -> Path:
    root = SHARED_DATA / "modelnet10"
    if not root.is_dir():
        pytest.skip("../shared/data/modelnet10 is absent")
    return root


# A tiny classifier job: trains in seconds on 2 cores.
TINY = ["model.num_points=128", "data.num_points=128", "model.embed_dim=12", "model.k=8",
        "model.reducers=[2,2,2]", "model.dim_expansion=[2,2,1]", "model.blocks=[1,1,1]",
        "model.surface_neighbours=[8,4,null]", "model.head_dims=[32]", "data.train_size=96",
        "data.val_size=24", "data.test_size=24", "train.batch_size=16", "train.epochs=2"]


@pytest.fixture(scope="session")
def tiny_run(tmp_path_factory):
    """A finished tiny training run (output folder), shared by the CLI tests."""
    from pointenet.cli.main import main

    out = tmp_path_factory.mktemp("tiny")
    assert main(["train", "--out", str(out), "--no-progress", *TINY]) == 0
    return out


def run(capsys, *argv):
    """``pointenet ARGV...`` in this process: (exit code, stdout, stderr)."""
    from pointenet.cli.main import main

    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err
