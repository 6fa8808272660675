"""Neural networks of PA-QMIX: multi-head attention, the partial-attention utility network, the mixer.

* :class:`MultiHeadAttention` -- the paper's multi-head self-attention, written out.
* :class:`PartialAttentionEncoder` -- one neighbour's ``(w + 1) x 4`` history -> one embedding ``E'``
  (options beyond the paper: ``history_norm="window"``, ``positional_encoding=True``).
* :class:`AgentQNetwork` -- ``S_i(t) -> Q_i(., a)``; ``attention=False`` is the VQMIX ablation.
* :class:`QMixer` -- the monotone QMIX mixing network with state hypernetworks and an alive mask.
"""

from pamerge.nn.agent import AgentQNetwork, obs_dim_for, relative_histories, split_information_state
from pamerge.nn.attention import (
    MultiHeadAttention,
    PartialAttentionEncoder,
    scaled_dot_product_attention,
    sinusoidal_table,
    softmax_last,
    temporal_weights,
    window_normalise,
)
from pamerge.nn.mixer import QMixer

__all__ = [
    "MultiHeadAttention",
    "PartialAttentionEncoder",
    "AgentQNetwork",
    "QMixer",
    "scaled_dot_product_attention",
    "softmax_last",
    "temporal_weights",
    "obs_dim_for",
    "split_information_state",
    "relative_histories",
    "sinusoidal_table",
    "window_normalise",
]
