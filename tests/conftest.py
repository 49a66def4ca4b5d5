"""Shared fixtures: dtype, device, seeded generators, trained LASA policies (fitted once)."""

from __future__ import annotations

import os
import warnings

import pytest
import torch

# 2 threads on the 2-core CI machine; LSDTORCH_TEST_THREADS=1 when the machine is shared
# (oversubscribed OpenMP threads slow every small op down by an order of magnitude)
torch.set_num_threads(int(os.environ.get("LSDTORCH_TEST_THREADS", "2")))

DEVICES = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])

#: A small fit configuration: the same code paths as the default, a fraction of the work,
#: and the plain fit (the trajectory refinement has its own tests, tests/test_refine.py).
SMALL = {
    "refinement.iterations": 0,
    "energy.centers": 8,
    "controller.centers": 8,
    "verification.subdivision": 1,
    "verification.starts": 16,
    "verbose": False,
}


@pytest.fixture(params=DEVICES)
def device(request):
    return torch.device(request.param)


@pytest.fixture
def dtype():
    return torch.float64


@pytest.fixture
def gen():
    return torch.Generator().manual_seed(1234)


_FITS: dict[str, object] = {}


def fitted(name: str):
    """A LASA fit with the default configuration, shared across the session."""
    if name not in _FITS:
        from lsdtorch import fit, load_lasa

        with warnings.catch_warnings():
            warnings.simplefilter(
                "error", category=UserWarning
            )  # an unverified fit fails the tests
            _FITS[name] = fit(load_lasa(name), verbose=False)
    return _FITS[name]
