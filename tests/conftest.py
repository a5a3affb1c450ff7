"""Shared pytest configuration."""

import os

import torch

# Two cores on CI, shared with collector worker processes: one intra-op thread per process
# avoids oversubscription (tiny tensors gain nothing from a second thread).
torch.set_num_threads(int(os.environ.get("MEMNAV_TEST_THREADS", "1")))
