"""Multi-head attention written out, and the partial-attention encoder of one vehicle history.

Axis vocabulary of the shape comments: ``B`` batch (any leading axes flattened into one), ``T`` time
steps of the window (``w + 1``), ``F`` kinematic features (4: x, y, v, a), ``H`` heads, ``D`` model
width (``d_model``), ``d`` width of one head (``D / H``).

Paper, section "Attention Neural Networks" (eqs. (3)-(4)): for head ``j``

    Q_j = S W_Q^j,  K_j = S W_K^j,  V_j = S W_V^j,
    A_j = softmax(Q_j K_j^T / sqrt(d_j)),  Z_j = A_j V_j,
    Z = [Z_1 ... Z_H] W_O.

Section "Partial Attention" (eqs. (13)-(22), as the compiled paper numbers them): ``LN`` over the 4
features of every row, a linear embedding ``4 -> D``, ``MHA``, a fixed temporal weighting
``E = Z^T alpha`` with ``alpha = softmax(linspace(0.5, 1, w + 1))``, then ``E' = LN(E + FFN(E))``.

Two options of the encoder are not in the paper; they test why its learned attention stays close to
uniform (:mod:`pamerge.probe`, notebook 09). The defaults are the paper's encoder, parameter for parameter:

* ``history_norm="window"`` (:func:`window_normalise`) replaces the per-row ``LN``: each feature is
  standardised across the window's ``T`` steps, so that the small changes within one second of driving
  become differences of order 1 between the rows (and so between their keys), and the window's mean and
  spread are embedded by a linear map added to every row, so nothing the paper's encoder sees is lost.
* ``positional_encoding=True`` adds a learned per-step embedding (initialised with the sinusoidal table,
  :func:`sinusoidal_table`) to the embedded rows: without it the attention is permutation-equivariant in
  time and can tell the steps apart only by their content.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn

from pamerge.config import HISTORY_NORMS, N_FEATURES  # N_FEATURES: (x, y, v, a) per time step

__all__ = [
    "softmax_last",
    "scaled_dot_product_attention",
    "temporal_weights",
    "sinusoidal_table",
    "window_normalise",
    "WINDOW_STD_FLOOR",
    "MultiHeadAttention",
    "PartialAttentionEncoder",
]


def softmax_last(x: Tensor) -> Tensor:
    """Numerically stable softmax over the last axis, written out.

    Same values as ``torch.softmax(x, -1)``; on CPU it is several times faster for the short rows
    used here (T = 10), where torch's kernel vectorises poorly.
    """
    e = (x - x.amax(dim=-1, keepdim=True)).exp()
    return e / e.sum(dim=-1, keepdim=True)


def scaled_dot_product_attention(q: Tensor, k: Tensor, v: Tensor) -> tuple[Tensor, Tensor]:
    """``softmax(q k^T / sqrt(d)) v`` and the attention weights.

    Args:
        q, k, v: ``(..., T, d)`` queries, keys and values (any leading axes, e.g. ``(B, H)``).

    Returns:
        ``(z, a)``: ``z`` is ``(..., T, d)``; ``a`` is ``(..., T, T)``, each row a distribution over
        the keys (rows sum to 1).
    """
    d = q.shape[-1]
    scores = q @ k.transpose(-2, -1) / math.sqrt(d)  # (..., T, T)
    a = softmax_last(scores)  # (..., T, T)
    return a @ v, a  # (..., T, d), (..., T, T)


def temporal_weights(n_steps: int, low: float = 0.5, high: float = 1.0) -> Tensor:
    """The paper's fixed temporal weights ``alpha = softmax(linspace(low, high, n_steps))``.

    Increasing in time, so the newest row (last) weighs most; sums to 1. Shape ``(T,)``.
    """
    if n_steps < 1:
        raise ValueError(f"n_steps = {n_steps} is invalid: must be >= 1")
    return torch.softmax(torch.linspace(low, high, n_steps), dim=0)


WINDOW_STD_FLOOR = 0.01
"""Smallest spread :func:`window_normalise` divides by, in the networks' scaled units (``feature_scale``:
1 m of x, 0.1 m of y, 0.1 m/s, 0.05 m/s^2). A fixed floor rather than a learned scale: a feature constant
over the window (y in a lane, a at a steady command) must stay 0, not become float noise blown up to 1."""


def window_normalise(hist: Tensor, floor: float = WINDOW_STD_FLOOR) -> tuple[Tensor, Tensor]:
    """Standardise each feature of each history across its time steps.

    Args:
        hist: ``(B, T, F)`` histories, oldest row first.
        floor: the smallest spread divided by (see :data:`WINDOW_STD_FLOOR`).

    Returns:
        ``(rows, stats)``: ``rows`` ``(B, T, F)`` is ``(hist - mean_T) / sqrt(var_T + floor^2)``, each
        feature with mean 0 over the window; ``stats`` ``(B, 2F)`` is ``[mean_T, std_T]``, what the rows no
        longer hold (with it the map is invertible). An all-zero history gives zeros for both.
    """
    mean = hist.mean(dim=1, keepdim=True)  # (B, 1, F)
    var = hist.var(dim=1, unbiased=False, keepdim=True)  # (B, 1, F)
    rows = (hist - mean) / torch.sqrt(var + floor**2)  # (B, T, F)
    return rows, torch.cat([mean, var.sqrt()], dim=-1).squeeze(1)  # (B, T, F), (B, 2F)


def sinusoidal_table(n_steps: int, d_model: int) -> Tensor:
    """The sinusoidal position table of "Attention Is All You Need": ``(T, D)``, row ``t`` holds
    ``sin(t / 10000^(2i/D))`` in the even and ``cos`` in the odd columns (entries in [-1, 1])."""
    pos = torch.arange(n_steps, dtype=torch.float32)[:, None]  # (T, 1)
    freq = torch.exp(
        -math.log(10000.0) * torch.arange(0, d_model, 2, dtype=torch.float32) / d_model
    )  # (ceil(D/2),)
    table = torch.zeros(n_steps, d_model)
    table[:, 0::2] = torch.sin(pos * freq)
    table[:, 1::2] = torch.cos(pos * freq[: d_model // 2])
    return table  # (T, D)


class MultiHeadAttention(nn.Module):
    """Self-attention with ``n_heads`` heads, as in the paper (and ``torch.nn.MultiheadAttention``).

    The per-head projections ``W_Q^j, W_K^j, W_V^j in R^{D x d}`` are held side by side as one
    ``D x D`` linear map each (head ``j`` owns output columns ``j d .. (j+1) d``); ``W_O`` is
    ``out_proj``. Biases are included so the module matches ``torch.nn.MultiheadAttention`` exactly
    (copy its weights with :meth:`load_from_torch`).

    Args:
        d_model: ``D``, width of the input and output tokens.
        n_heads: ``H``; must divide ``d_model``.
    """

    def __init__(self, d_model: int, n_heads: int) -> None:
        super().__init__()
        if d_model < 1 or n_heads < 1 or d_model % n_heads:
            raise ValueError(f"n_heads = {n_heads} must divide d_model = {d_model} (both >= 1)")
        self.d_model = d_model
        self.n_heads = n_heads
        self.head_dim = d_model // n_heads
        self.q_proj = nn.Linear(d_model, d_model)
        self.k_proj = nn.Linear(d_model, d_model)
        self.v_proj = nn.Linear(d_model, d_model)
        self.out_proj = nn.Linear(d_model, d_model)

    def _split_heads(self, x: Tensor) -> Tensor:
        b, t, _ = x.shape
        return x.view(b, t, self.n_heads, self.head_dim).transpose(1, 2)  # (B, H, T, d)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Attend over the time axis.

        Args:
            x: ``(B, T, D)`` input tokens.

        Returns:
            ``(z, attn)``: ``z`` is ``(B, T, D)``; ``attn`` is ``(B, H, T, T)``, the per-head weights
            ``A_j`` (row = query step, column = key step).
        """
        b, t, _ = x.shape
        q = self._split_heads(self.q_proj(x))  # (B, H, T, d)
        k = self._split_heads(self.k_proj(x))  # (B, H, T, d)
        v = self._split_heads(self.v_proj(x))  # (B, H, T, d)
        z, attn = scaled_dot_product_attention(q, k, v)  # (B, H, T, d), (B, H, T, T)
        z = z.transpose(1, 2).reshape(b, t, self.d_model)  # concat heads: (B, T, D)
        return self.out_proj(z), attn  # (B, T, D), (B, H, T, T)

    @torch.no_grad()
    def load_from_torch(self, mha: nn.MultiheadAttention) -> MultiHeadAttention:
        """Copy the weights of a ``torch.nn.MultiheadAttention`` (same ``D``, ``H``, with biases).

        Afterwards ``self(x)`` equals ``mha(x, x, x, average_attn_weights=False)`` (for
        ``batch_first=True``; transpose the input otherwise). Returns ``self``.
        """
        if mha.embed_dim != self.d_model or mha.num_heads != self.n_heads:
            raise ValueError(
                f"shape mismatch: torch MHA has D={mha.embed_dim}, H={mha.num_heads}; "
                f"this one has D={self.d_model}, H={self.n_heads}"
            )
        if mha.in_proj_weight is None or mha.in_proj_bias is None or mha.out_proj.bias is None:
            raise ValueError(
                "the torch MHA must use a packed in_proj with biases (kdim = vdim = D, bias=True)"
            )
        w_q, w_k, w_v = mha.in_proj_weight.chunk(3, dim=0)  # 3 x (D, D)
        b_q, b_k, b_v = mha.in_proj_bias.chunk(3, dim=0)  # 3 x (D,)
        for lin, w, bias in (
            (self.q_proj, w_q, b_q),
            (self.k_proj, w_k, b_k),
            (self.v_proj, w_v, b_v),
            (self.out_proj, mha.out_proj.weight, mha.out_proj.bias),
        ):
            lin.weight.copy_(w)
            lin.bias.copy_(bias)
        return self

    def to_torch(self, batch_first: bool = True) -> nn.MultiheadAttention:
        """A ``torch.nn.MultiheadAttention`` holding a copy of these weights."""
        mha = nn.MultiheadAttention(self.d_model, self.n_heads, batch_first=batch_first)
        with torch.no_grad():
            mha.in_proj_weight.copy_(
                torch.cat([self.q_proj.weight, self.k_proj.weight, self.v_proj.weight])
            )
            mha.in_proj_bias.copy_(
                torch.cat([self.q_proj.bias, self.k_proj.bias, self.v_proj.bias])
            )
            mha.out_proj.weight.copy_(self.out_proj.weight)
            mha.out_proj.bias.copy_(self.out_proj.bias)
        return mha


class PartialAttentionEncoder(nn.Module):
    """Encode one neighbour's history ``(w + 1) x 4`` into one embedding ``E'`` of width ``D``.

    ``LN`` (eps 1e-5) over the 4 features of each row -> linear ``4 -> D`` -> ``MHA`` -> fixed
    temporal weights ``E = Z^T alpha`` -> ``E' = LN(E + FFN(E))`` with ``FFN = Linear-ReLU-Linear``.

    With ``attention=False`` (the VQMIX ablation: the paper's eqs. (17) and (18) omitted) the ``MHA``
    step is skipped (``Z = X``) and the module holds no attention parameters.

    The multi-head attention has no positional encoding, so it is permutation-equivariant in time;
    the order of the rows enters only through ``alpha`` (newest weighs most). And since ``Z`` has no
    residual path, uniform attention makes every row of ``Z`` the same mean, so ``alpha`` then weighs
    equal rows: an encoder whose attention is uniform cannot see the order of the history at all.

    Options not in the paper (module docstring): ``history_norm="window"`` swaps the per-row ``LN`` for
    :func:`window_normalise` plus a linear embedding ``2F -> D`` of the window's mean and spread, added
    to every embedded row (module ``window_stats``; no ``input_norm``); ``positional_encoding=True``
    adds the learned ``(T, D)`` parameter ``position`` to the embedded rows. With the defaults the
    module's parameters, their order and its outputs are the paper's encoder's.

    Args:
        window: ``w``; histories have ``T = w + 1`` rows, oldest first.
        d_model: ``D``.
        n_heads: ``H`` (unused when ``attention=False``).
        ffn_hidden: hidden width of the FFN.
        attention: build and use the ``MHA`` step.
        history_norm: ``"row"`` (the paper) or ``"window"``.
        positional_encoding: add a learned per-step embedding (the paper: False).
    """

    def __init__(
        self,
        window: int,
        d_model: int,
        n_heads: int,
        ffn_hidden: int,
        attention: bool = True,
        history_norm: str = "row",
        positional_encoding: bool = False,
    ) -> None:
        super().__init__()
        if window < 0:
            raise ValueError(f"window = {window} is invalid: must be >= 0")
        if history_norm not in HISTORY_NORMS:
            raise ValueError(
                f"history_norm = {history_norm!r} is invalid: choose one of {list(HISTORY_NORMS)}"
            )
        if not isinstance(positional_encoding, bool):
            raise ValueError(
                f"positional_encoding = {positional_encoding!r} is invalid: must be True or False"
            )
        self.window = window
        self.d_model = d_model
        self.history_norm = history_norm
        # Modules are created in the paper encoder's order (input_norm, embed, mha, ffn, output_norm), and
        # the optional ones after them, so a default encoder draws the same initial weights from a seed.
        self.input_norm: nn.LayerNorm | None = (
            nn.LayerNorm(N_FEATURES, eps=1e-5) if history_norm == "row" else None
        )
        self.embed = nn.Linear(N_FEATURES, d_model)
        self.mha: MultiHeadAttention | None = (
            MultiHeadAttention(d_model, n_heads) if attention else None
        )
        self.ffn = nn.Sequential(
            nn.Linear(d_model, ffn_hidden), nn.ReLU(), nn.Linear(ffn_hidden, d_model)
        )
        self.output_norm = nn.LayerNorm(d_model, eps=1e-5)
        self.alpha: Tensor
        self.register_buffer("alpha", temporal_weights(window + 1))  # (T,), fixed, not learned
        self.window_stats: nn.Linear | None = (
            nn.Linear(2 * N_FEATURES, d_model) if history_norm == "window" else None
        )
        self.position: nn.Parameter | None = (
            nn.Parameter(sinusoidal_table(window + 1, d_model))  # (T, D)
            if positional_encoding
            else None
        )

    @property
    def attention(self) -> bool:
        """Whether the ``MHA`` step is used (False for VQMIX)."""
        return self.mha is not None

    @property
    def positional_encoding(self) -> bool:
        """Whether a per-step embedding is added to the embedded rows."""
        return self.position is not None

    def tokens(self, hist: Tensor) -> Tensor:
        """The rows the attention reads: ``(B, T, 4) -> (B, T, D)`` (normalised, embedded, + position)."""
        t = self.window + 1
        if hist.ndim != 3 or hist.shape[1:] != (t, N_FEATURES):
            raise ValueError(f"hist must be (B, {t}, {N_FEATURES}); got {tuple(hist.shape)}")
        if self.input_norm is not None:
            x = self.embed(self.input_norm(hist))  # (B, T, D)
        else:
            assert self.window_stats is not None
            rows, stats = window_normalise(hist)  # (B, T, F), (B, 2F)
            x = self.embed(rows) + self.window_stats(stats)[:, None, :]  # (B, T, D)
        if self.position is not None:
            x = x + self.position  # (B, T, D) + (T, D)
        return x

    def forward(self, hist: Tensor) -> tuple[Tensor, Tensor | None]:
        """Encode a batch of histories.

        Args:
            hist: ``(B, T, 4)`` rows ``(x, y, v, a)``, oldest first; all-zero rows (no vehicle) are fine.

        Returns:
            ``(e, attn)``: ``e`` is ``(B, D)``; ``attn`` is ``(B, H, T, T)``, or None without attention.
        """
        x = self.tokens(hist)  # (B, T, D)
        attn: Tensor | None = None
        z = x
        if self.mha is not None:
            z, attn = self.mha(x)  # (B, T, D), (B, H, T, T)
        e = torch.einsum("btd,t->bd", z, self.alpha)  # E = Z^T alpha: (B, D)
        return self.output_norm(e + self.ffn(e)), attn  # (B, D)

    def encode(self, hist: Tensor) -> Tensor:
        """``E'`` of :meth:`forward`, ``(B, T, 4) -> (B, D)``, without the attention weights and in far
        fewer and smaller operations: what learning differentiates. The same function as
        ``forward(hist)[0]``, equal to it up to float rounding (``tests/test_attention.py``).

        Three identities make it cheaper; none changes what is computed:

        * the pooling ``E = Z^T alpha`` is linear, so it is done before ``W_O`` (``sum alpha = 1`` carries
          the bias through) and, for ``Z = A V``, before ``V``: ``E = (alpha^T A) V`` needs one weighted
          row of ``V`` per head (``beta_h = alpha^T A_h``, a distribution over the key steps), not ``T``;
        * the tokens are one affine map of the 4 numbers of each row, ``X = R W_e^T + c`` (``R`` the
          normalised rows, ``c`` the embedding's bias plus, with ``history_norm="window"``, the
          embedded window statistics), so every projection of them is affine in ``R`` too. With
          ``A_q,h = W_Q^h W_e`` (``d x 4``) and so on, ``Q``, ``K`` and ``V`` are never formed: the
          scores of head ``h`` are ``(R_i G_h + g_h) . R_j / sqrt(d)`` with the ``4 x 4`` matrix
          ``G_h = A_q,h^T A_k,h``, and ``E = sum_h (beta_h R) (W_O^h A_v,h)^T + const``;
        * a softmax does not change when a constant is added to its whole row, so the score terms that
          depend on the query step alone (``K``'s bias among them) are left out.

        Without attention (VQMIX, ``Z = X``) the rows are pooled before the embedding. With the positional
        encoding the tokens are no longer one affine map of the rows; this then returns
        ``forward(hist)[0]``.
        """
        if self.mha is not None and self.position is not None:
            return self.forward(hist)[0]
        t = self.window + 1
        if hist.ndim != 3 or hist.shape[1:] != (t, N_FEATURES):
            raise ValueError(f"hist must be (B, {t}, {N_FEATURES}); got {tuple(hist.shape)}")
        b = hist.shape[0]
        if self.input_norm is not None:
            rows = self.input_norm(hist)  # R: (B, T, F)
            offset = self.embed.bias  # c: (D,)
        else:
            assert self.window_stats is not None
            rows, stats = window_normalise(hist)  # (B, T, F), (B, 2F)
            offset = self.embed.bias + self.window_stats(stats)  # c: (B, D)
        w_e = self.embed.weight  # W_e: (D, F)
        if self.mha is None:  # E = alpha^T X = (alpha^T R) W_e^T + c (+ alpha^T P)
            pooled = torch.einsum("btf,t->bf", rows, self.alpha)  # (B, F)
            e = pooled @ w_e.T + offset  # (B, D)
            if self.position is not None:
                e = e + self.alpha @ self.position  # (B, D) + (D,)
            return self.output_norm(e + self.ffn(e))
        mha = self.mha
        h, d, f = mha.n_heads, mha.head_dim, N_FEATURES
        a_q = (mha.q_proj.weight @ w_e).view(h, d, f)  # A_q,h: (H, d, F)
        a_k = (mha.k_proj.weight @ w_e).view(h, d, f)  # A_k,h: (H, d, F)
        a_v = (mha.v_proj.weight @ w_e).view(h, d, f)  # A_v,h: (H, d, F)
        c_q = nn.functional.linear(offset, mha.q_proj.weight, mha.q_proj.bias)  # (D,) or (B, D)
        c_q = c_q.view(-1, h, d)  # Q's constant part, per head: (1|B, H, d)
        c_v = nn.functional.linear(offset, mha.v_proj.weight, mha.v_proj.bias)  # (D,) or (B, D)
        scale = 1.0 / math.sqrt(d)
        g_mat = torch.einsum("hdf,hdg->fhg", a_q, a_k) * scale  # G_h / sqrt(d): (F, H, F)
        g_vec = torch.einsum("bhd,hdg->bhg", c_q, a_k) * scale  # g_h / sqrt(d): (1|B, H, F)
        p = (rows @ g_mat.reshape(f, h * f)).view(b, t, h, f)  # R_i G_h: (B, T, H, F)
        p = p + g_vec[:, None]  # R_i G_h + g_h: (B, T, H, F)
        p = p.transpose(1, 2).reshape(b, h * t, f)  # (B, H T_i, F): head, then query step
        # Key step first, query step last: the score product, the softmax over the keys and the pooling
        # over the queries then each run along long contiguous rows, not many rows of T = w + 1 values.
        scores = rows @ p.transpose(1, 2)  # (B, T_j, H T_i)
        a = torch.softmax(scores, dim=1)  # A: (B, T_j, H T_i), sums to 1 over the key steps T_j
        beta = a.view(b, t, h, t) @ self.alpha  # alpha^T A_h: (B, T_j, H)
        u = beta.transpose(1, 2) @ rows  # beta_h R: (B, H, F)
        w_o = mha.out_proj.weight  # (D, D), input columns grouped by head
        w_vo = torch.einsum("ehd,hdf->hfe", w_o.view(-1, h, d), a_v).reshape(h * f, -1)  # (H F, D)
        e = u.reshape(b, h * f) @ w_vo + nn.functional.linear(c_v, w_o, mha.out_proj.bias)  # (B, D)
        return self.output_norm(e + self.ffn(e))  # (B, D)
