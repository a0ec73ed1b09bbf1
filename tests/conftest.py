"""Fixtures shared by the test modules (the settings and the tiny models they use are in tests/tiny.py)."""

import pytest
import torch as th
from tiny import ALGORITHMS, TINY_ELUE, TINY_PEARL, TinyAlgorithm


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    """One torch thread for the whole run: the test networks are too small for two threads to pay off."""
    previous = th.get_num_threads()
    th.set_num_threads(1)
    yield
    th.set_num_threads(previous)


@pytest.fixture(params=ALGORITHMS, ids=lambda algorithm: algorithm.name)
def algorithm(request) -> TinyAlgorithm:
    """Each meta-RL algorithm of the package in turn (ELUE, PEARL), with its tiny settings."""
    return request.param


@pytest.fixture(scope="session")
def tiny_elue():
    """``tiny_elue(env=None, n_envs=1, **kwargs)``: a tiny seeded ELUE (``TinyAlgorithm.model``)."""
    return TINY_ELUE.model


@pytest.fixture(scope="session")
def tiny_pearl():
    """``tiny_pearl(env=None, n_envs=1, **kwargs)``: a tiny seeded PEARL (``TinyAlgorithm.model``)."""
    return TINY_PEARL.model
