"""memnav_rl.modules: the paper's policies (§IV) and the DNC memory, as TorchRL modules.

Every memory core (``LSTMCore``, ``GRUCore``, ``DNCModule``, ``WindowTransformerModule``,
``LRUModule``) follows one recurrent-core protocol (:mod:`memnav_rl.modules._recurrent_core`),
and :func:`make_policy` builds each arch from a registry. Beyond the paper: the GRU,
windowed-transformer and LRU cores of the ``"gru"``, ``"transformer"`` and ``"lru"`` policies.

>>> from memnav_rl.modules import make_policy
>>> make_policy("dnc").arch
'dnc'
"""

from memnav_rl.modules.dnc import DNCModule
from memnav_rl.modules.gru import GRUCore
from memnav_rl.modules.lru import LinearRecurrentUnit, LRUModule, linear_scan
from memnav_rl.modules.lstm import LSTMCore
from memnav_rl.modules.memory import DNCMemory
from memnav_rl.modules.policies import (
    ACTION_HEADS,
    ARCHS,
    ClampedNormal,
    MemoryPolicy,
    make_policy,
    recurrent_state_keys,
)
from memnav_rl.modules.transformer import WindowTransformerModule
from memnav_rl.modules.window_state import (
    WINDOW_STATE_KEY,
    unpack_window_state,
    window_state_layout,
)

__all__ = [
    "ACTION_HEADS",
    "ARCHS",
    "WINDOW_STATE_KEY",
    "ClampedNormal",
    "DNCMemory",
    "DNCModule",
    "GRUCore",
    "LRUModule",
    "LSTMCore",
    "LinearRecurrentUnit",
    "MemoryPolicy",
    "WindowTransformerModule",
    "linear_scan",
    "make_policy",
    "recurrent_state_keys",
    "unpack_window_state",
    "window_state_layout",
]

