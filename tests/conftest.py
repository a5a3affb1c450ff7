"""Shared pytest configuration."""

import os

import torch

# Two cores on CI: keep torch from oversubscribing them across test processes.
torch.set_num_threads(int(os.environ.get("MEMNAV_TEST_THREADS", "2")))
