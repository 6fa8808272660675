"""Every exercise checker: the reference solution passes, a stub is "not answered yet", each usual
mistake (written as a student would write it) gets a message that names it, an answer that calls the
library piece it should rebuild fails, and the hint comes in two steps."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from torch.nn import functional as F

from pamerge import evaluate
from pamerge.analysis import received_weight
from pamerge.exercises import NOT_DONE, Feedback, solutions
from pamerge.exercises._feedback import CALLED_LIBRARY, reset_tries
from pamerge.exercises.attention import check_encoder, check_multihead_attention, check_s_prime
from pamerge.exercises.dec_pomdp import check_information_states, check_velocity_term
from pamerge.exercises.evaluation import check_paired_difference
from pamerge.exercises.qmix import check_q_tot
from pamerge.exercises.recording import check_received_weights
from pamerge.exercises.reward import check_reward_by_hand
from pamerge.exercises.training import check_qmix_loss
from pamerge.nn import MultiHeadAttention, PartialAttentionEncoder
from pamerge.observation import information_states, neighbours
from pamerge.stats import confidence_interval, paired_difference


def stub(*args):
    raise NotImplementedError


@pytest.fixture(autouse=True)
def _fresh_tries():
    reset_tries()  # every test starts as a first try
    yield
    reset_tries()


def assert_fails(fb: Feedback, *words: str) -> None:
    assert isinstance(fb, Feedback) and not fb.passed, str(fb)
    text = str(fb)
    assert text.startswith("Not yet: ") and "Hint: " in text, text
    for w in words:
        assert w in text, (w, text)


def test_feedback_reads_as_a_verdict():
    assert str(Feedback(True, "fine")) == "Correct: fine" and Feedback(True, "fine")
    fb = Feedback(False, "wrong", "try this")
    assert str(fb) == "Not yet: wrong\nHint: try this" and not fb
    fb = Feedback(False, "wrong", "idea", steps="do this")
    assert str(fb) == "Not yet: wrong\nHint: idea\nSteps: do this"


def test_hints_come_in_two_steps():
    """The idea first; the steps after a second failed try or on request; a stub is no try."""
    check = check_velocity_term
    first = check(stub)
    assert first.not_done and first.hint == check.idea and not first.steps
    assert "hint=True" in str(first) and check.steps not in str(first)

    def wrong(s, c, w):
        return 0.0

    assert check(stub).steps == ""  # stubs do not count as tries
    one = check(wrong)
    assert one.hint == check.idea and not one.steps and check.steps not in str(one)
    two = check(wrong)
    assert two.steps == check.steps and f"Steps: {check.steps}" in str(two)
    assert check(solutions.velocity_term).passed  # a pass starts the count again
    assert not check(wrong).steps
    assert check(wrong, hint=True).steps == check.steps  # on request at once


def test_a_broken_answer_is_reported_not_raised():
    assert_fails(check_velocity_term(lambda s, c, w: 1 / 0), "ZeroDivisionError")
    assert_fails(check_velocity_term(lambda s, c, w: "fast"), "one number")
    assert_fails(check_velocity_term(lambda s, c, w: None), NOT_DONE)


# --- lesson 01: S_i(t) -------------------------------------------------------------------------------
def _frames(snaps, n, t):
    frames = [np.stack([s.x, s.y, s.v, s.a], axis=1) * s.present[:, None] for s in snaps[-t:]]
    return [np.zeros((n, 4))] * (t - len(frames)) + frames


def _info(
    snaps,
    cfg,
    *,
    newest_first=False,
    fortran=False,
    swap=False,
    minus_one=False,
    per_row=False,
    first_rows=False,
    pad_end=False,
    own_oldest=False,
    no_own=False,
    fixed_window=None,
):
    # One student's S_i(t), with one of the usual slips switched on.
    n = cfg.n_vehicles
    t = (fixed_window if fixed_window is not None else cfg.window) + 1
    chosen = snaps[:t] if first_rows else snaps[-t:]
    frames = [np.stack([s.x, s.y, s.v, s.a], 1) * s.present[:, None] for s in chosen]
    pad = [np.zeros((n, 4))] * (t - len(frames))
    hist = np.stack(frames + pad if pad_end else pad + frames, axis=1)  # (N, T, 4)
    front, opp = neighbours(snaps[-1], cfg.merge_position)
    rows = hist if minus_one else np.concatenate([hist, np.zeros((1, t, 4))])
    f_rows, o_rows = rows[front], rows[opp]
    if per_row:  # whoever was in front at each step
        f_rows, o_rows = np.zeros((n, t, 4)), np.zeros((n, t, 4))
        for k, s in enumerate(snaps[-t:]):
            r = t - len(snaps[-t:]) + k
            fk, ok = neighbours(s, cfg.merge_position)
            frame = np.concatenate(
                [np.stack([s.x, s.y, s.v, s.a], 1) * s.present[:, None], np.zeros((1, 4))]
            )
            f_rows[:, r], o_rows[:, r] = frame[fk], frame[ok]
    if newest_first:
        f_rows, o_rows = f_rows[:, ::-1], o_rows[:, ::-1]
    if fortran:
        f_rows, o_rows = f_rows.transpose(0, 2, 1), o_rows.transpose(0, 2, 1)
    if swap:
        f_rows, o_rows = o_rows, f_rows
    own = hist[:, 0] if own_oldest else hist[:, -1]
    blocks = [f_rows.reshape(n, -1), o_rows.reshape(n, -1)]
    return np.concatenate(blocks if no_own else [own, *blocks], axis=1)


def test_information_states_checker():
    assert check_information_states(solutions.information_states).passed
    assert check_information_states(_info).passed  # an independent right answer
    assert_fails(check_information_states(stub), NOT_DONE)
    cases = {
        "newest_first": "oldest row first",
        "fortran": "column-major",
        "swap": "F and O are swapped",
        "minus_one": "a[-1] is the last row",
        "per_row": "i's front vehicle now",
        "first_rows": "the oldest w + 1 snapshots",
        "pad_end": "pad with zero rows at the start",
        "own_oldest": "own state S̄_i is taken from the oldest row",
        "no_own": "the own state S̄_i(t) (4 numbers) comes first",
    }
    for flag, words in cases.items():
        assert_fails(check_information_states(lambda s, c, f=flag: _info(s, c, **{f: True})), words)
    # 84 numbers hard-coded (w = 9) fail on the w = 3 history
    assert_fails(
        check_information_states(lambda s, c: _info(s, c, fixed_window=9)), "84 is for w = 9"
    )


def test_the_reference_information_states_are_the_envs_on_a_real_episode():
    """What lesson 01 invites: the solution on the live episode's snapshots equals the env's S_i(t)."""
    from pamerge.config import PRESETS
    from pamerge.env import MergeEnv
    from pamerge.policies import RandomPolicy
    from pamerge.runner import rollout

    cfg = PRESETS["tiny"].scenario
    env = MergeEnv(cfg, seed=0)
    try:
        snaps, checked = [], 0
        for step in rollout(env, RandomPolicy(seed=1), 8):
            if not snaps:
                snaps.append(step.state.snapshot)
            snaps.append(step.next.snapshot)
            got = solutions.information_states(snaps, cfg)  # float64; the env stores float32
            assert np.allclose(got, step.next.obs, rtol=1e-6, atol=1e-4)
            checked += 1
    finally:
        env.close()
    assert checked > cfg.window + 1


def test_information_states_checker_refuses_the_library():
    from pamerge.observation import KinematicHistory

    def library(snaps, cfg):
        hist = KinematicHistory(cfg.n_vehicles, cfg.window)
        for s in snaps:
            hist.push(s)
        return information_states(hist.data, *neighbours(snaps[-1], cfg.merge_position))

    assert_fails(check_information_states(library), CALLED_LIBRARY, "pamerge.observation")

    def builder_only(snaps, cfg):
        hist = np.stack(_frames(snaps, cfg.n_vehicles, cfg.window + 1), axis=1)
        return information_states(hist, *neighbours(snaps[-1], cfg.merge_position))

    assert_fails(check_information_states(builder_only), CALLED_LIBRARY, "information_states")


# --- lesson 01: the velocity term --------------------------------------------------------------------
def test_velocity_term_checker():
    assert check_velocity_term(solutions.velocity_term).passed
    assert_fails(check_velocity_term(stub), NOT_DONE)
    assert_fails(check_velocity_term(lambda s, c, w: -solutions.velocity_term(s, c, w)), "sign")
    assert_fails(
        check_velocity_term(lambda s, c, w: -3.0 * np.abs(s.v[s.present] - 15.0).sum() / 15.0),
        "Table III's c6 = 3 and v_desired = 15 are typed in",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -3.0 * np.abs(s.v[s.present] - c.v_desired).sum() / c.v_desired
        ),
        "c6 = 3 is typed in",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * np.abs(s.v[s.present] - 15.0).sum() / 15.0
        ),
        "v_desired = 15 is typed in",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * np.abs(s.v - c.v_desired).sum() / c.v_desired
        ),
        "absent slots",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * np.abs(s.v[s.present] - c.v_desired).sum()
        ),
        "divided by v_desired",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * ((s.v[s.present] - c.v_desired) ** 2).sum() / c.v_desired
        ),
        "squared",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * np.abs(s.v[s.present] - c.v_desired).mean() / c.v_desired
        ),
        "a mean over the vehicles",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -np.abs(s.v[s.present] - c.v_desired).sum() / c.v_desired
        ),
        "c6 (weights.velocity) is missing",
    )
    assert_fails(
        check_velocity_term(
            lambda s, c, w: -w.velocity * (s.v[s.present] - c.v_desired).sum() / c.v_desired
        ),
        "lost its absolute value",
    )


# --- lesson 02: multi-head attention -----------------------------------------------------------------
def _attention(
    x, w, h, scale=None, dim=-1, out_proj=True, merge_t=True, split_t=True, wt=True, bias=True
):
    B, T, D = x.shape
    d = D // h

    def lin(name, y):
        out = y @ (w[name + ".weight"].T if wt else w[name + ".weight"])
        return out + w[name + ".bias"] if bias else out

    def heads(y):
        return y.reshape(B, T, h, d).transpose(1, 2) if split_t else y.reshape(B, h, T, d)

    q, k, v = (heads(lin(n, x)) for n in ("q_proj", "k_proj", "v_proj"))
    a = torch.softmax(q @ k.transpose(-1, -2) / (scale or math.sqrt(d)), dim=dim)
    z = (a @ v).transpose(1, 2).reshape(B, T, D) if merge_t else (a @ v).reshape(B, T, D)
    return (lin("out_proj", z) if out_proj else z), a


def test_multihead_attention_checker():
    assert check_multihead_attention(solutions.attention).passed
    assert check_multihead_attention(_attention).passed
    assert_fails(check_multihead_attention(stub), NOT_DONE)
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, split_t=False)),
        "reshape(B, H, T, d)",
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, merge_t=False)),
        "merged without transposing",
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, scale=1.0)), "sqrt(d)"
    )
    assert_fails(
        check_multihead_attention(
            lambda x, w, h: _attention(x, w, h, scale=math.sqrt(x.shape[-1]))
        ),
        "sqrt(D)",
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, dim=-2)), "over the queries"
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, out_proj=False)), "out_proj"
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, wt=False)), "x @ W.T + b"
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, h, bias=False)), "biases"
    )
    assert_fails(
        check_multihead_attention(lambda x, w, h: _attention(x, w, 4)), "case 1"
    )  # H typed in
    assert_fails(check_multihead_attention(lambda x, w, h: _attention(x, w, h)[0]), "pair")
    assert_fails(
        check_multihead_attention(
            lambda x, w, h: (_attention(x, w, h)[0], _attention(x, w, h)[1].mean(1))
        ),
        "do not average them",
    )


def test_multihead_attention_checker_refuses_the_library():
    def library(x, w, h):
        mha = MultiHeadAttention(x.shape[-1], h)
        mha.load_state_dict(w)
        return mha(x)

    assert_fails(check_multihead_attention(library), CALLED_LIBRARY, "MultiHeadAttention")

    def torch_mha(x, w, h):
        mha = MultiHeadAttention(x.shape[-1], h)
        mha.load_state_dict(w)
        ref = mha.to_torch()
        z, a = ref(x, x, x, average_attn_weights=False)
        return z, a

    assert_fails(check_multihead_attention(torch_mha), CALLED_LIBRARY)

    def sdpa(x, w, h):
        B, T, D = x.shape
        q, k, v = (
            (x @ w[n + ".weight"].T + w[n + ".bias"]).reshape(B, T, h, D // h).transpose(1, 2)
            for n in ("q_proj", "k_proj", "v_proj")
        )
        z = F.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(B, T, D)
        return z @ w["out_proj.weight"].T + w["out_proj.bias"], None

    assert_fails(check_multihead_attention(sdpa), CALLED_LIBRARY, "scaled_dot_product_attention")


# --- lesson 02: the encoder --------------------------------------------------------------------------
def _encoder(
    hist,
    w,
    h,
    *,
    var_unbiased=False,
    eps=1e-5,
    axis=-1,
    affine=True,
    alpha="ok",
    residual=True,
    out_ln=True,
    act=torch.relu,
    mha_residual=False,
    skip_in_ln=False,
    embed_first=False,
):
    def ln(y, name, ax=-1):
        mean = y.mean(ax, keepdim=True)
        var = y.var(ax, keepdim=True) if var_unbiased else y.var(ax, unbiased=False, keepdim=True)
        out = (y - mean) / torch.sqrt(var + eps)
        return out * w[name + ".weight"] + w[name + ".bias"] if affine else out

    T = hist.shape[1]
    normed = hist if skip_in_ln or embed_first else ln(hist, "input_norm", axis)
    x = normed @ w["embed.weight"].T + w["embed.bias"]
    if (
        embed_first
    ):  # normalise the embedded rows instead (a LayerNorm without weights of that width)
        x = (x - x.mean(-1, keepdim=True)) / torch.sqrt(
            x.var(-1, unbiased=False, keepdim=True) + 1e-5
        )
    z = _attention(x, {k[4:]: v for k, v in w.items() if k.startswith("mha.")}, h)[0]
    if mha_residual:
        z = x + z
    a = {
        "ok": torch.softmax(torch.linspace(0.5, 1.0, T), 0),
        "mean": torch.ones(T) / T,
        "reversed": torch.softmax(torch.linspace(1.0, 0.5, T), 0),
        "raw": torch.linspace(0.5, 1.0, T),
        "zero_one": torch.softmax(torch.linspace(0.0, 1.0, T), 0),
    }
    e = z[:, -1] if alpha == "last" else (z * a[alpha][None, :, None]).sum(1)
    f = act(e @ w["ffn.0.weight"].T + w["ffn.0.bias"]) @ w["ffn.2.weight"].T + w["ffn.2.bias"]
    e = e + f if residual else f
    return ln(e, "output_norm") if out_ln else e


def test_encoder_checker():
    assert check_encoder(solutions.encoder).passed
    assert check_encoder(_encoder).passed
    assert_fails(check_encoder(stub), NOT_DONE)
    cases = {
        "unbiased variance": {"var_unbiased": True},
        "NaN": {"eps": 0.0},
        "over the time axis": {"axis": 1},
        "affine step": {"affine": False},
        "input_norm) is missing": {"skip_in_ln": True},
        "alpha is uniform": {"alpha": "mean"},
        "alpha is reversed": {"alpha": "reversed"},
        "it is the softmax of that": {"alpha": "raw"},
        "Psi runs from 0.5 to 1": {"alpha": "zero_one"},
        "only the newest row is kept": {"alpha": "last"},
        "residual is missing": {"residual": False},
        "output_norm) is missing": {"out_ln": False},
        "GELU": {"act": F.gelu},
        "Z = X + MHA(X)": {"mha_residual": True},
        "the paper normalises the 4 features, then embeds": {"embed_first": True},
    }
    for words, flags in cases.items():
        assert_fails(check_encoder(lambda hist, w, h, f=flags: _encoder(hist, w, h, **f)), words)
    assert_fails(check_encoder(lambda hist, w, h: _encoder(hist, w, h)[:, :4]), "shape")


def test_encoder_checker_refuses_the_library():
    def library(hist, w, h):
        enc = PartialAttentionEncoder(
            hist.shape[1] - 1, w["embed.weight"].shape[0], h, w["ffn.0.weight"].shape[0]
        )
        enc.load_state_dict(w, strict=False)
        return enc(hist)[0]

    assert_fails(check_encoder(library), CALLED_LIBRARY, "PartialAttentionEncoder")

    def library_alpha(hist, w, h):
        from pamerge.nn import temporal_weights

        return _encoder(hist, w, h) + 0 * temporal_weights(hist.shape[1]).sum()

    assert_fails(check_encoder(library_alpha), CALLED_LIBRARY, "temporal_weights")


# --- lesson 02: S' -----------------------------------------------------------------------------------
def _s_prime(obs, w, window, h, *, scale="all", swap=False, same=False, columns=False, order="ok"):
    T = window + 1
    rows = obs.unflatten(-1, (1 + 2 * T, 4))
    if scale == "all":
        rows = rows * w["feature_scale"]
    elif scale == "hist":
        rows = torch.cat([rows[:, :1], rows[:, 1:] * w["feature_scale"]], 1)
    own = rows[:, 0]
    if columns:
        flat = rows[:, 1:].flatten(1)
        front = flat[:, : 4 * T].reshape(-1, 4, T).transpose(1, 2)
        opp = flat[:, 4 * T :].reshape(-1, 4, T).transpose(1, 2)
    else:
        front, opp = rows[:, 1 : 1 + T], rows[:, 1 + T :]
    wf = {k[6:]: v for k, v in w.items() if k.startswith("front.")}
    wo = {k[9:]: v for k, v in w.items() if k.startswith("opposite.")}
    if swap:
        wf, wo = wo, wf
    if same:
        wo = wf
    e_f, e_o = _encoder(front, wf, h), _encoder(opp, wo, h)
    parts = {"ok": [own, e_f, e_o], "last": [e_f, e_o, own], "fo": [own, e_o, e_f]}[order]
    return torch.cat(parts, -1)


def test_s_prime_checker():
    assert check_s_prime(solutions.s_prime).passed
    assert check_s_prime(_s_prime).passed
    assert_fails(check_s_prime(stub), NOT_DONE)
    cases = {
        "is not scaled": {"scale": "none"},
        "only the histories are scaled": {"scale": "hist"},
        "encoders are swapped": {"swap": True},
        "both histories go through the 'front.' encoder": {"same": True},
        "column by column": {"columns": True},
        "own state first": {"order": "last"},
        "E'_F and E'_O are in the wrong order": {"order": "fo"},
    }
    for words, flags in cases.items():
        assert_fails(
            check_s_prime(lambda o, w, win, h, f=flags: _s_prime(o, w, win, h, **f)), words
        )
    # a scale typed in (the default feature_scale) fails on the second case's scale
    default = torch.tensor([0.01, 0.1, 0.1, 0.2])
    assert_fails(
        check_s_prime(lambda o, w, win, h: _s_prime(o, {**w, "feature_scale": default}, win, h)),
        "case 1",
    )


def test_s_prime_checker_refuses_the_library():
    from pamerge.config import ModelConfig
    from pamerge.nn import AgentQNetwork

    def library(obs, w, window, h):
        d = w["front.embed.weight"].shape[0]
        model = ModelConfig(
            d_model=d, n_heads=h, ffn_hidden=w["front.ffn.0.weight"].shape[0], q_hidden=8
        )
        net = AgentQNetwork(model, window, n_actions=3)
        net.load_state_dict(w, strict=False)
        return net.embed(obs)

    assert_fails(check_s_prime(library), CALLED_LIBRARY, "AgentQNetwork")


# --- lesson 03 ---------------------------------------------------------------------------------------
def _q_tot(
    q,
    state,
    mixer,
    mask,
    use_mask=True,
    abs1=True,
    abs2=True,
    act=F.elu,
    b1=True,
    v=True,
    scale=True,
    en=False,
    squeeze=True,
):
    if scale and mixer.state_scale is not None:
        state = state * mixer.state_scale
    if use_mask:
        q = q * mask
    n, e = mixer.n_agents, mixer.embed_dim
    w1 = mixer.hyper_w1(state)
    w1 = w1.reshape(-1, e, n).transpose(1, 2) if en else w1.reshape(-1, n, e)
    w2 = mixer.hyper_w2(state)
    w1 = w1.abs() if abs1 else w1
    w2 = w2.abs() if abs2 else w2
    h = (q.unsqueeze(1) @ w1).squeeze(1) + (mixer.hyper_b1(state) if b1 else 0)
    h = act(h) if act is not None else h
    value = mixer.hyper_v(state).squeeze(-1) if squeeze else mixer.hyper_v(state)
    return (h * w2).sum(-1) + (value if v else 0)


def test_q_tot_checker():
    assert check_q_tot(solutions.q_tot).passed
    assert check_q_tot(_q_tot).passed
    assert_fails(check_q_tot(stub), NOT_DONE)
    cases = {
        "multiply q by the mask": {"use_mask": False},
        "absolute value of both": {"abs1": False, "abs2": False},
        "take the absolute value of hyper_w2(s) too": {"abs2": False},
        "take the absolute value of hyper_w1(s) too": {"abs1": False},
        "ReLU between the two mixing layers": {"act": torch.relu},
        "ELU between the two mixing layers is missing": {"act": None},
        "b_1": {"b1": False},
        "V(s)": {"v": False},
        "state is not scaled": {"scale": False},
        "reshape to (B, N, E)": {"en": True},
        "squeeze its last axis": {"squeeze": False},
    }
    for words, flags in cases.items():
        assert_fails(check_q_tot(lambda *a, f=flags: _q_tot(*a, **f)), words)
    assert_fails(check_q_tot(lambda q, *a: q), "shape")


def test_q_tot_checker_refuses_the_library():
    assert_fails(check_q_tot(lambda q, s, mixer, m: mixer(q, s, m)), CALLED_LIBRARY, "QMixer")

    def weights(q, s, mixer, m):
        w1, b1, w2, v = mixer.mixing_weights(s)
        return (F.elu(((q * m).unsqueeze(1) @ w1).squeeze(1) + b1) * w2).sum(-1) + v

    assert_fails(check_q_tot(weights), CALLED_LIBRARY, "mixing_weights")


# --- lesson 04 ---------------------------------------------------------------------------------------
def test_reward_by_hand_checker():
    velocity, reward = solutions.reward_by_hand()
    assert check_reward_by_hand(velocity, reward).passed
    assert_fails(check_reward_by_hand(None, None), NOT_DONE)
    assert_fails(check_reward_by_hand(-velocity, reward), "sign")
    assert_fails(check_reward_by_hand(0.0, reward), "do not cancel")
    assert_fails(check_reward_by_hand(-3.0 * 12.0, reward), "divide the deviation")
    assert_fails(check_reward_by_hand(velocity / 2, reward), "both agents")
    assert_fails(check_reward_by_hand(velocity, reward - velocity), "includes the velocity term")
    assert_fails(check_reward_by_hand(velocity, 0.5 * 30 + velocity), "c3 = 0.9")
    assert_fails(check_reward_by_hand(velocity, 0.9 * 9 + 0.5 * 21 + velocity), "swapped")
    assert_fails(check_reward_by_hand(velocity, velocity), "flow terms are missing")
    assert_fails(check_reward_by_hand("fast", 1.0), "two numbers")
    reset_tries()
    assert check_reward_by_hand.steps not in str(check_reward_by_hand(None, None))


# --- lesson 05: the loss -----------------------------------------------------------------------------
def _loss(
    batch,
    learner,
    scale,
    *,
    done=True,
    next_mask="next",
    mask=True,
    scaled="reward",
    plain=None,
    roles="ok",
    greedy=False,
    swap_states=False,
    reduce="mean",
    gamma=None,
    no_grad=True,
    detach_q=False,
):
    cfg = learner.train_cfg
    B = batch.obs.shape[0]
    obs, nxt = torch.from_numpy(batch.obs), torch.from_numpy(batch.next_obs)
    alive, nalive = torch.from_numpy(batch.alive), torch.from_numpy(batch.next_alive)
    q_all = learner.agent(obs)
    q = (
        q_all.max(-1).values
        if greedy
        else q_all.gather(-1, torch.from_numpy(batch.actions)[..., None]).squeeze(-1)
    )
    s, s2 = obs.reshape(B, -1), nxt.reshape(B, -1)
    if swap_states:
        s, s2 = s2, s
    q_tot = learner.mixer(q, s, alive if mask else None)
    if detach_q:
        q_tot = q_tot.detach()
    double = cfg.double_q if plain is None else not plain
    ctx = torch.no_grad() if no_grad else torch.enable_grad()
    with ctx:
        if roles == "online_value":
            qv = learner.agent(nxt)
        elif roles == "swapped":
            qv = learner.agent(nxt)
        else:
            qv = learner.target_agent(nxt)
        if double:
            picker = learner.target_agent if roles == "swapped" else learner.agent
            best = qv.gather(-1, picker(nxt).argmax(-1, keepdim=True)).squeeze(-1)
        else:
            best = qv.max(-1).values
        m = {"next": nalive, "alive": alive, "none": None}[next_mask]
        nt = learner.target_mixer(best, s2, m)
        r = torch.from_numpy(batch.reward)
        d = torch.from_numpy(batch.done) if done else torch.zeros(B)
        g = cfg.gamma if gamma is None else gamma
        if scaled == "reward":
            y = scale * r + g * (1 - d) * nt
        elif scaled == "none":
            y = r + g * (1 - d) * nt
        else:
            y = scale * (r + g * (1 - d) * nt)
    if reduce == "huber":
        return F.smooth_l1_loss(q_tot, y)
    sq = (y - q_tot) ** 2
    return {"mean": sq.mean(), "sum": sq.sum(), "half": 0.5 * sq.mean(), "none": sq}[reduce]


@pytest.mark.parametrize(
    "flags, words",
    [
        ({"done": False}, "(1 - batch.done)"),
        ({"next_mask": "alive"}, "it needs batch.next_alive"),
        ({"next_mask": "none"}, "the target mixer has no mask"),
        ({"mask": False}, "the online mixer has no mask"),
        ({"scaled": "none"}, "the reward is not scaled"),
        ({"scaled": "all"}, "the whole target is scaled"),
        ({"plain": True}, "this is the paper's target"),
        ({"roles": "swapped"}, "double-Q roles are swapped"),
        ({"roles": "online_value"}, "comes from the online network"),
        ({"greedy": True}, "the value of the actions taken"),
        ({"swap_states": True}, "each other's state"),
        ({"reduce": "sum"}, "summed over the batch"),
        ({"reduce": "half"}, "halved"),
        ({"reduce": "huber"}, "Huber"),
        ({"gamma": 0.99}, "gamma is 0.99 typed in"),
        ({"reduce": "none"}, "it is one number"),
        ({"detach_q": True}, "carries no gradient"),
    ],
)
def test_qmix_loss_checker_names_each_mistake(flags, words):
    assert_fails(check_qmix_loss(lambda b, lr, s: _loss(b, lr, s, **flags)), words)


def test_qmix_loss_checker():
    assert check_qmix_loss(solutions.qmix_loss).passed
    assert check_qmix_loss(_loss).passed
    assert_fails(check_qmix_loss(stub), NOT_DONE)
    # the paper's target (no double-Q) passes the case with double_q False, not the other
    assert_fails(
        check_qmix_loss(lambda b, lr, s: _loss(b, lr, s, plain=False)), "case 1", "double-Q target"
    )
    assert_fails(check_qmix_loss(lambda b, lr, s: _loss(b, lr, s).item()), "torch tensor")


def test_qmix_loss_checker_catches_a_target_with_gradient():
    # the double-Q value taken from the online network outside no_grad: named by value already; a
    # right value whose target carries gradient is named by the gradients.
    def leaky(b, lr, s):
        right = _loss(b, lr, s)
        obs = torch.from_numpy(b.next_obs)
        return (
            right
            + 0.0 * lr.agent(obs).sum()
            + (lr.agent(obs).sum() - lr.agent(obs).sum().detach()) * 1e-3
        )

    assert_fails(check_qmix_loss(leaky), "gradients differ")


def test_qmix_loss_checker_refuses_the_library():
    assert_fails(
        check_qmix_loss(lambda b, lr, s: lr.loss(b, s)), CALLED_LIBRARY, "QMixLearner.loss"
    )

    def helpers(b, lr, s):
        from pamerge.qmix import td_target

        return (
            _loss(b, lr, s)
            + 0 * td_target(torch.zeros(1), torch.zeros(1), torch.zeros(1), 0.9).sum()
        )

    assert_fails(check_qmix_loss(helpers), CALLED_LIBRARY, "td_target")


# --- lesson 06 ---------------------------------------------------------------------------------------
def test_paired_difference_checker():
    assert check_paired_difference(solutions.paired_difference).passed
    assert check_paired_difference(
        lambda a, b: confidence_interval(a - b)
    ).passed  # allowed: the t step
    assert_fails(check_paired_difference(stub), NOT_DONE)

    def unpaired(a, b):
        return np.mean(a) - np.mean(b), math.hypot(
            confidence_interval(a)[1], confidence_interval(b)[1]
        )

    def normal(a, b):
        return np.mean(a - b), 1.96 * np.std(a - b, ddof=1) / math.sqrt(len(a))

    def ddof0(a, b):
        return np.mean(a - b), 2.201 * np.std(a - b) / math.sqrt(len(a))

    def std_error(a, b):
        return np.mean(a - b), np.std(a - b, ddof=1) / math.sqrt(len(a))

    def std_only(a, b):
        return np.mean(a - b), np.std(a - b, ddof=1)

    named = {
        "unpaired": unpaired,
        "the sign": lambda a, b: solutions.paired_difference(b, a),
        "Student's t": normal,
        "ddof=0": ddof0,
        "the standard error": std_error,
        "the standard deviation of the differences": std_only,
    }
    messages = set()
    for words, fn in named.items():
        fb = check_paired_difference(fn)
        assert_fails(fb, words)
        messages.add(fb.message)
    assert len(messages) == len(named)  # each mistake its own message
    assert_fails(check_paired_difference(lambda a, b: 3.0), "pair")


def test_paired_difference_checker_refuses_the_library():
    assert_fails(check_paired_difference(paired_difference), CALLED_LIBRARY, "paired_difference")
    assert_fails(
        check_paired_difference(lambda a, b: evaluate.paired_difference(list(a), list(b))),
        CALLED_LIBRARY,  # the re-export under pamerge.evaluate is the same function
    )


def test_paired_difference_pairs_by_scenario():
    a, b = [10.0, 20.0, 30.0, 41.0], [9.0, 19.0, 28.0, 40.0]
    mean, half = paired_difference(a, b)
    assert mean == pytest.approx(1.25) and half == pytest.approx(
        3.182 * np.std([1, 1, 2, 1], ddof=1) / 2
    )
    # far narrower than the unpaired interval: the scenario-to-scenario spread cancels
    assert half < confidence_interval(a)[1] / 10
    by_seed = paired_difference({3: 10.0, 1: 20.0, 2: 5.0}, {1: 18.0, 3: 9.0, 7: 0.0})
    assert by_seed == pytest.approx(confidence_interval([2.0, 1.0]))  # seeds 1 and 3, in seed order
    with pytest.raises(ValueError, match="same non-zero length"):
        paired_difference([1.0, 2.0], [1.0])
    with pytest.raises(ValueError, match="share no scenario"):
        paired_difference({1: 1.0}, {2: 1.0})
    with pytest.raises(ValueError, match="not one of each"):
        paired_difference({1: 1.0}, [1.0])


# --- lesson 07 ---------------------------------------------------------------------------------------
def test_received_weights_checker():
    assert check_received_weights(solutions.received_weights).passed
    assert_fails(check_received_weights(stub), NOT_DONE)
    named = {
        "averaged over the keys": lambda a: a.mean(axis=(1, 3)),
        "a sum, not a mean": lambda a: a.sum(axis=(1, 2)),
        "first head": lambda a: a[:, 0].mean(axis=1),
        "newest query": lambda a: a[:, :, -1].mean(axis=1),
        "heads (axis 1)": lambda a: a.mean(axis=2),
        "only one axis was averaged": lambda a: a.mean(axis=1),
        "the keys were averaged away": lambda a: a.mean(axis=(2, 3)),
    }
    messages = set()
    for words, fn in named.items():
        fb = check_received_weights(fn)
        assert_fails(fb, words)
        messages.add(fb.message)
    assert len(messages) == len(named)


def test_received_weights_checker_refuses_the_library():
    assert_fails(
        check_received_weights(lambda a: received_weight(a).mean(axis=1)),
        CALLED_LIBRARY,
        "received_weight",
    )


# --- two-step hints in every lesson ------------------------------------------------------------------
def _wrong_answers():
    # (checker, an answer that is wrong but not a stub), one per checker of lessons 06-09
    from pamerge.exercises.attention_analysis import check_window_normalise
    from pamerge.exercises.highway import check_decision_step

    return [
        (check_paired_difference, lambda a, b: (np.mean(a - b), 0.0)),
        (check_received_weights, lambda att: att.sum(axis=(1, 2))),
        (check_decision_step, lambda x, v, a, dt, n: (x + v * dt, v + a * dt)),
        (check_window_normalise, lambda h, f: h),
    ]


@pytest.mark.parametrize("check, wrong", _wrong_answers(), ids=lambda c: getattr(c, "__name__", ""))
def test_lessons_06_to_09_give_the_idea_then_the_steps(check, wrong):
    assert check.idea and check.steps and check.steps not in check.idea
    first = check(stub)
    assert first.not_done and first.hint == check.idea and check.steps not in str(first)
    assert "hint=True" in str(first)
    one = check(wrong)
    assert not one.passed and one.hint == check.idea and not one.steps, str(one)
    two = check(wrong)
    assert two.steps == check.steps and f"Steps: {check.steps}" in str(two)
    assert check(wrong, hint=True).steps == check.steps
