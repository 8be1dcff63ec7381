"""Shared fixtures and marker handling.

* ``gpu`` tests skip without CUDA; ``hardware`` tests skip unless ``PARCO_SERIAL_PORT``
  names a real Dynamixel bus; ``needs_data`` tests use the ``shared_sample`` fixture,
  which skips cleanly when ``../shared/data/humanml3d_sample`` is absent.
"""
from __future__ import annotations

import os
from pathlib import Path

import pytest

# the default run uses CasADi's SX virtual machine for the IK (compiling the NLP takes ~10 s per
# config); tests that compile set PARCO_IK_JIT themselves
os.environ.setdefault("PARCO_IK_JIT", "0")

REPO = Path(__file__).resolve().parents[1]
SHARED_SAMPLE = REPO.parent / "shared" / "data" / "humanml3d_sample"


def pytest_collection_modifyitems(config, items):
    has_port = bool(os.environ.get("PARCO_SERIAL_PORT"))
    for item in items:
        if item.get_closest_marker("hardware") and not has_port:
            item.add_marker(pytest.mark.skip(reason="needs a real servo bus: set PARCO_SERIAL_PORT"))
        if item.get_closest_marker("gpu"):
            try:
                import torch
                ok = torch.cuda.is_available()
            except ImportError:
                ok = False
            if not ok:
                item.add_marker(pytest.mark.skip(reason="needs a CUDA device"))


@pytest.fixture(scope="session")
def shared_sample() -> Path:
    """The real HumanML3D clip folder beside the checkout; skips when absent."""
    if not (SHARED_SAMPLE / "new_joint_vecs").is_dir():
        pytest.skip(f"HumanML3D sample not found at {SHARED_SAMPLE}")
    return SHARED_SAMPLE


@pytest.fixture
def torch_one_thread():
    """One intra-op thread: on a busy 2-core machine a 2-thread pool stalls tiny ops."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def torch_one_thread_seeded(torch_one_thread):
    """``torch_one_thread`` plus torch seed 0."""
    import torch

    torch.manual_seed(0)
