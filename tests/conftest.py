from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.zenoh_util import free_port  # noqa: F401  (re-exported for the tests)

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "tests" / "data"
SAMPLE = DATA / "cmu_sample.npz"
SHIPPED_CHECKPOINT = ROOT / "edge" / "assets" / "transfusion-cmu.safetensors"


@pytest.fixture
def port() -> int:
    return free_port()


@pytest.fixture(scope="session")
def sample_dataset():
    from trainer.data.dataset import load_dataset

    return load_dataset(SAMPLE)


TRAINS = ("tiny_checkpoint",)  # fixtures that train a model: a test using one is marked e2e


@pytest.hookimpl(tryfirst=True)  # before -m deselects
def pytest_collection_modifyitems(items) -> None:
    """Marks ``e2e`` every test that uses a fixture in ``TRAINS`` (its first use trains for half a minute)."""
    for item in items:
        if any(name in TRAINS for name in getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.e2e)


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory) -> Path:
    """A small real model, trained briefly on the shipped sample (global coordinates, x0-prediction); a test
    that uses it is marked ``e2e`` (``TRAINS``)."""
    from edge.typedconfig import from_dict
    from trainer.config import TrainConfig
    from trainer.train import train

    out = tmp_path_factory.mktemp("tiny")
    cfg = from_dict(TrainConfig, {
        "data": {"path": str(SAMPLE), "validation_fraction": 0.0},
        "model": {"width": 32, "heads": 4, "depth": 3, "ff_width": 64, "dropout": 0.0, "prediction": "x0",
                  "coordinates": "global", "normalise": "dct"},
        "optim": {"batch_size": 16, "iterations": 60},
        "sampling": {"ddim_steps": 5},
        "run": {"out": str(out), "log_every": 20, "checkpoint_every": 1000},
    })
    return train(cfg)


def make_frames(n: int = 200, joints: int = 17, rate: float = 50.0, seed: int = 0) -> np.ndarray:
    """Smooth synthetic motion ``[n, joints, 3]`` (for unit tests that need no real data)."""
    rng = np.random.default_rng(seed)
    t = np.arange(n)[:, None, None] / rate
    base = rng.normal(0, 0.3, (1, joints, 3))
    freq = rng.uniform(0.2, 1.0, (1, joints, 3))
    return (base + 0.1 * np.sin(2 * np.pi * freq * t)).astype(np.float32)


torch.set_num_threads(int(os.environ.get("TEST_TORCH_THREADS", "2")))
