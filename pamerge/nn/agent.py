"""The QMIX utility network of one agent: partial attention over its two neighbours' histories.

Input: the information state ``S_i(t)`` (paper, eq. ``agent_state``) of length ``4 + 8 (w + 1)``,
laid out as ``[own (x, y, v, a)] + vec(F) + vec(O)``, each ``vec`` row-major over a
``(w + 1) x 4`` history with the oldest row first and the newest last.

Output: one value per action, ``Q_i(o_i, .)``.

Axis vocabulary: ``B`` batch, ``N`` agents (any leading axes are allowed and kept), ``T = w + 1``
time steps, ``F = 4`` features, ``H`` heads, ``D`` model width, ``A`` actions.

Deliberate addition to the paper: every 4-feature group ``(x, y, v, a)`` is first multiplied by the
fixed buffer ``ModelConfig.feature_scale`` (default ``(0.01, 0.1, 0.1, 0.2)``). Raw ``x`` runs over
0..400 m while ``a`` is a few m/s^2; the per-row LayerNorm of the histories would otherwise be
dominated by ``x``, and the agent's own state (which the paper feeds to the Q-head unnormalised)
would reach the MLP at a scale of hundreds.

Input-representation option (``ModelConfig.history_features``, not in the paper): ``"relative"`` feeds the
encoders each neighbour row minus the ego vehicle's own state (:func:`relative_histories`). ``S_i`` holds
the ego's state only at the newest step ``t``, so every row is taken relative to that one state: row ``k``
of F becomes ``(x_k - x_i(t), y_k - y_i(t), v_k - v_i(t), a_k - a_i(t))`` -- for the front vehicle's newest
row the gap (plus a length), the relative speed and the relative acceleration. Rows with no vehicle stay
all-zero, as they are in ``S_i``. The own state still reaches the Q-head unchanged.
"""

from __future__ import annotations

import warnings
import weakref

import torch
from torch import Tensor, nn

from pamerge.config import HISTORY_FEATURES, N_FEATURES, ModelConfig, obs_dim_for
from pamerge.nn.attention import PartialAttentionEncoder

__all__ = ["obs_dim_for", "split_information_state", "relative_histories", "AgentQNetwork"]

# Traces of AgentQNetwork.decide, per network and input shape. Kept outside the modules so that copying or
# pickling a network never meets a TorchScript object.
_TRACES: weakref.WeakKeyDictionary[nn.Module, dict] = weakref.WeakKeyDictionary()


class _WithAttention(nn.Module):
    """``obs -> (Q, attention_front, attention_opposite)``: what a trace of one decision returns."""

    def __init__(self, net: AgentQNetwork) -> None:
        super().__init__()
        self.net = net

    def forward(self, obs: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        q = self.net(obs)
        attention = self.net.last_attention
        assert attention is not None
        return q, attention["front"], attention["opposite"]


def split_information_state(obs: Tensor, window: int) -> tuple[Tensor, Tensor, Tensor]:
    """Split ``S_i(t)`` ``(..., 4 + 8 (w + 1))`` into ``(own (..., 4), F (..., T, 4), O (..., T, 4))``."""
    t = window + 1
    if obs.shape[-1] != obs_dim_for(window):
        raise ValueError(
            f"obs has last axis {obs.shape[-1]}; window {window} needs {obs_dim_for(window)}"
        )
    rows = obs.unflatten(-1, (1 + 2 * t, N_FEATURES))  # (..., 1 + 2T, F)
    return rows[..., 0, :], rows[..., 1 : 1 + t, :], rows[..., 1 + t :, :]


def relative_histories(own: Tensor, hist: Tensor) -> Tensor:
    """Each row of ``hist`` ``(..., T, F)`` minus the ego's newest state ``own`` ``(..., F)``.

    Rows that are all zero (no vehicle then) stay zero: subtracting ``own`` from them would invent a
    vehicle at the ego's negative position. Returns ``(..., T, F)``.
    """
    present = (hist != 0).any(dim=-1, keepdim=True)  # (..., T, 1)
    return torch.where(present, hist - own.unsqueeze(-2), torch.zeros_like(hist))  # (..., T, F)


class AgentQNetwork(nn.Module):
    """PA-QMIX utility network (or its VQMIX ablation with ``attention=False``).

    ``S_i -> scale -> (own, F, O)``; ``E'_F = enc_F(F)``, ``E'_O = enc_O(O)`` (separate weights);
    ``S'_i = [own, E'_F, E'_O]`` of length ``4 + 2 D``; ``Q_i = MLP(S'_i)`` with one hidden ReLU layer
    of ``model.q_hidden`` units. Weights are shared across agents: any leading axes pass through.

    After each forward call, :attr:`last_attention` holds the (detached) attention weights of that
    call, for recordings and teaching.

    Args:
        model: sizes (``d_model``, ``n_heads``, ``ffn_hidden``, ``q_hidden``, ``feature_scale``) and the
            encoders' input representation (``history_features``, ``history_norm``, ``positional_encoding``).
        window: ``w``.
        n_actions: ``A`` (paper: 9).
        attention: False builds VQMIX (no attention parameters).
    """

    def __init__(
        self, model: ModelConfig, window: int, n_actions: int = 9, attention: bool = True
    ) -> None:
        super().__init__()
        if n_actions < 1:
            raise ValueError(f"n_actions = {n_actions} is invalid: must be >= 1")
        self.window = window
        self.n_actions = n_actions
        self.obs_dim = obs_dim_for(window)
        self.embed_dim = N_FEATURES + 2 * model.d_model
        self.history_features = model.history_features
        if self.history_features not in HISTORY_FEATURES:
            raise ValueError(
                f"history_features = {self.history_features!r} is invalid: choose one of "
                f"{list(HISTORY_FEATURES)}"
            )
        self.feature_scale: Tensor
        self.register_buffer(
            "feature_scale", torch.tensor(model.feature_scale, dtype=torch.float32)
        )  # (F,)

        def encoder() -> PartialAttentionEncoder:
            return PartialAttentionEncoder(
                window,
                model.d_model,
                model.n_heads,
                model.ffn_hidden,
                attention,
                history_norm=model.history_norm,
                positional_encoding=model.positional_encoding,
            )

        self.front = encoder()  # E'_F: the front vehicle's history
        self.opposite = encoder()  # E'_O: the opposite vehicle's history, separate weights
        self.q_head = nn.Sequential(
            nn.Linear(self.embed_dim, model.q_hidden),
            nn.ReLU(),
            nn.Linear(model.q_hidden, n_actions),
        )
        self._last_attention: dict[str, Tensor] | None = None

    @property
    def attention(self) -> bool:
        """Whether the encoders use multi-head attention (False for VQMIX)."""
        return self.front.attention

    @property
    def last_attention(self) -> dict[str, Tensor] | None:
        """``{"front": (..., H, T, T), "opposite": (..., H, T, T)}`` of the last call; None for VQMIX
        or before the first call."""
        return self._last_attention

    def scale(self, obs: Tensor) -> Tensor:
        """Multiply every ``(x, y, v, a)`` group of ``obs`` ``(..., obs_dim)`` by ``feature_scale``."""
        rows = obs.unflatten(-1, (-1, N_FEATURES))  # (..., 1 + 2T, F)
        return (rows * self.feature_scale).flatten(-2)  # (..., obs_dim)

    def embed(self, obs: Tensor) -> Tensor:
        """``S'_i = [own, E'_F, E'_O]``: ``(..., obs_dim) -> (..., 4 + 2 D)``. Updates :attr:`last_attention`."""
        lead = obs.shape[:-1]
        own, front, opposite = split_information_state(
            self.scale(obs), self.window
        )  # (..., F), 2x (..., T, F)
        if self.history_features == "relative":
            front, opposite = relative_histories(own, front), relative_histories(own, opposite)
        t = self.window + 1
        e_f, a_f = self.front(front.reshape(-1, t, N_FEATURES))  # (B', D), (B', H, T, T) | None
        e_o, a_o = self.opposite(
            opposite.reshape(-1, t, N_FEATURES)
        )  # (B', D), (B', H, T, T) | None
        if a_f is None or a_o is None:
            self._last_attention = None
        else:
            self._last_attention = {
                "front": a_f.detach().reshape(*lead, *a_f.shape[1:]),
                "opposite": a_o.detach().reshape(*lead, *a_o.shape[1:]),
            }
        e_f = e_f.reshape(*lead, -1)  # (..., D)
        e_o = e_o.reshape(*lead, -1)  # (..., D)
        return torch.cat([own, e_f, e_o], dim=-1)  # (..., 4 + 2D)

    def forward(self, obs: Tensor) -> Tensor:
        """Action values ``(..., obs_dim) -> (..., n_actions)``, e.g. ``(B, N, 84) -> (B, N, 9)``."""
        return self.q_head(self.embed(obs))

    def values(self, obs: Tensor) -> Tensor:
        """:meth:`forward`'s action values ``(..., obs_dim) -> (..., n_actions)`` for learning: each encoder
        through :meth:`PartialAttentionEncoder.encode <pamerge.nn.PartialAttentionEncoder.encode>`
        (the same function in far fewer and smaller operations, no attention weights), so equal to
        :meth:`forward` up to float rounding. Leaves :attr:`last_attention` as it was."""
        lead = obs.shape[:-1]
        own, front, opposite = split_information_state(
            self.scale(obs), self.window
        )  # (..., F), 2x (..., T, F)
        if self.history_features == "relative":
            front, opposite = relative_histories(own, front), relative_histories(own, opposite)
        t = self.window + 1
        e_f = self.front.encode(front.reshape(-1, t, N_FEATURES))  # (B', D)
        e_o = self.opposite.encode(opposite.reshape(-1, t, N_FEATURES))  # (B', D)
        s_prime = torch.cat([own.reshape(-1, N_FEATURES), e_f, e_o], dim=-1)  # (B', 4 + 2D)
        return self.q_head(s_prime).reshape(*lead, self.n_actions)  # (..., A)

    @torch.inference_mode()
    def decide(self, obs: Tensor) -> Tensor:
        """:meth:`forward` for acting (no gradient), the same numbers bit for bit, faster (no Python per op).

        One decision of ``N`` agents is ~80 small ops, so Python's per-op cost dominates it. The first
        call for a shape records a TorchScript trace of this network (the parameters are shared, so later
        weight updates are seen); later calls run the recorded aten ops without Python. CPU fusion is off
        in TorchScript by default, so the kernels are :meth:`forward`'s and so are the numbers
        (``tests/test_agent_network.py``). Falls back to :meth:`forward` where tracing is unavailable.
        Fills :attr:`last_attention` as :meth:`forward` does.
        """
        traces = _TRACES.setdefault(self, {})
        key = (tuple(obs.shape), obs.dtype)
        if key not in traces:
            traces[key] = None
            try:
                with (
                    warnings.catch_warnings()
                ):  # torch.jit.trace is deprecated, and warns on our shape checks
                    warnings.simplefilter("ignore")
                    traces[key] = torch.jit.trace(
                        _WithAttention(self) if self.attention else self, obs, check_trace=False
                    )
            except Exception:
                traces[key] = None
        traced = traces[key]
        if traced is None:
            return self(obs)
        if not self.attention:
            return traced(obs)
        q, a_f, a_o = traced(obs)
        lead = obs.shape[:-1]
        self._last_attention = {
            "front": a_f.reshape(*lead, *a_f.shape[-3:]),
            "opposite": a_o.reshape(*lead, *a_o.shape[-3:]),
        }
        return q

    def decide_with_attention(self, obs: Tensor) -> tuple[Tensor, dict[str, Tensor] | None]:
        """:meth:`decide`, with the attention weights of this decision returned beside the values:
        ``(Q (..., A), {"front": (..., H, T, T), "opposite": (..., H, T, T)} or None for VQMIX)``."""
        q = self.decide(obs)
        return q, self._last_attention
