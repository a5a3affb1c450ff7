"""memnav_rl.modules: the paper's policies (§IV) and the DNC memory, as TorchRL modules.

Every memory core (``LSTMCore``, ``GRUCore``, ``DNCModule``, ``WindowTransformerModule``,
``LRUModule``) follows one recurrent-core protocol (:mod:`memnav_rl.modules._recurrent_core`),
and :func:`make_policy` builds each arch from a registry. Beyond the paper: the GRU,
windowed-transformer and LRU cores of the ``"gru"``, ``"transformer"`` and ``"lru"`` policies,
and the continuous heads: one Gaussian, or a mixture of them (:mod:`memnav_rl.modules.mixture`).

>>> from memnav_rl.modules import make_policy
>>> make_policy("dnc").arch
'dnc'
"""

from memnav_rl.modules.dnc import DNCModule
from memnav_rl.modules.gru import GRUCore
from memnav_rl.modules.lru import LinearRecurrentUnit, LRUModule, linear_scan
from memnav_rl.modules.lstm import LSTMCore
from memnav_rl.modules.memory import DNCMemory
from memnav_rl.modules.mixture import (
    MIXTURE_COMPONENTS,
    AnchoredMixtureHead,
    ClampedMixture,
    MixtureHead,
    mixture_log_prob,
    residual_bounds,
)
from memnav_rl.modules.policies import (
    ACTION_HEADS,
    ARCHS,
    CONTINUOUS_HEADS,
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
    "CONTINUOUS_HEADS",
    "MIXTURE_COMPONENTS",
    "WINDOW_STATE_KEY",
    "AnchoredMixtureHead",
    "ClampedMixture",
    "ClampedNormal",
    "DNCMemory",
    "DNCModule",
    "GRUCore",
    "LRUModule",
    "LSTMCore",
    "LinearRecurrentUnit",
    "MemoryPolicy",
    "MixtureHead",
    "WindowTransformerModule",
    "linear_scan",
    "make_policy",
    "mixture_log_prob",
    "recurrent_state_keys",
    "residual_bounds",
    "unpack_window_state",
    "window_state_layout",
]

