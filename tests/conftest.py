"""Shared pytest configuration: threads, Hypothesis profiles, per-test seeding.

Property tests are derandomized by default (profile ``ci``): Hypothesis derives its examples
from each test's source, so every run, CI's included, tries the same examples and no example
database is read or written. To explore new examples locally, pick the random profile:

    HYPOTHESIS_PROFILE=explore .venv/bin/pytest tests/test_memory.py

and, once a failure is found, pin it with ``@example(...)`` so the default profile keeps it.
"""

import os
import random

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, settings

# Two cores on CI, shared with collector worker processes: one intra-op thread per process
# avoids oversubscription (tiny tensors gain nothing from a second thread).
torch.set_num_threads(int(os.environ.get("MEMNAV_TEST_THREADS", "1")))

settings.register_profile(
    "ci", derandomize=True, database=None, deadline=None, print_blob=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.register_profile("explore", derandomize=False, deadline=None, print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(autouse=True)
def _seed_global_generators():
    """Each test starts from the same global RNG state, whatever ran before it.

    Tests draw from explicit generators where they can; this covers the rest (parameter
    initialisation, ``torch.randn`` without a generator), so a test's outcome never
    depends on the order or the subset of tests that ran.
    """
    torch.manual_seed(0)
    np.random.seed(0)  # noqa: NPY002 (the legacy global state, for code that reads it)
    random.seed(0)
