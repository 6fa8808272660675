"""Tests of pamerge.safety: the shield's maths, its rule on real SUMO and highway-env states, the wrapper.

The property tests draw states from real episodes (tiny preset; random, idm-blind and a shipped PA-QMIX
policy, shielded and not) and check the rule where it matters: the one-step model against the
simulator, and that every state reached after an allowed action still leaves the braking action safe.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from pamerge.config import (
    PRESETS,
    Preset,
    SafetyConfig,
    ScenarioConfig,
    get_preset,
)
from pamerge.decision import Decision
from pamerge.env import MergeEnv
from pamerge.policies import RandomPolicy, load_policy, make_env, make_policy
from pamerge.pretrained import policy_path
from pamerge.runner import rollout, run_episode
from pamerge.safety import (
    GOES_FIRST,
    NO_CONFLICT,
    YIELDS,
    Shield,
    ShieldedDecision,
    ShieldedPolicy,
    braking_distance,
    path_coordinate,
    rss_margin,
    safe_action_mask,
    shielded,
)
from pamerge.scenario import VehicleSpec

TINY = get_preset("tiny")
CFG = TINY.scenario
ACC = np.asarray(CFG.accelerations)
DT = CFG.step_length
M = SafetyConfig().min_gap
BRAKE = int(np.argmin(ACC))


def obs_row(ego, front=None, opp=None, window: int = CFG.window) -> np.ndarray:
    """An information state with the given newest rows (x, y, v, a); older history rows zero."""
    t = window + 1
    out = np.zeros(4 + 8 * t, dtype=np.float32)
    out[:4] = ego
    if front is not None:
        out[4 + 4 * (t - 1) : 4 + 4 * t] = front
    if opp is not None:
        out[4 + 4 * t + 4 * (t - 1) :] = opp
    return out


# -- SafetyConfig ----------------------------------------------------------------------------------
def test_safety_config_defaults_and_preset_record() -> None:
    s = SafetyConfig()
    assert s.enabled is False and s.leader_decel == 9.0 and s.min_gap == 1.0
    for preset in PRESETS.values():
        assert preset.safety == SafetyConfig()
        assert preset.to_dict()["safety"]["enabled"] is False
        assert Preset.from_dict(preset.to_dict()) == preset


def test_old_records_without_safety_section_load() -> None:
    old = PRESETS["small"].to_dict()
    del old["safety"]  # a config.json / checkpoint written before the section existed
    assert Preset.from_dict(old) == PRESETS["small"]
    assert load_policy(policy_path("pa-qmix")).preset.safety == SafetyConfig()


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("enabled", 1),
        ("min_gap", -0.5),
        ("min_gap", float("nan")),
        ("leader_decel", 0.0),
        ("leader_decel", "9"),
        ("tie_margin", -1.0),
        ("replacement", "best"),
    ],
)
def test_safety_config_rejects_bad_values_naming_the_field(field: str, value) -> None:
    with pytest.raises(ValueError, match=f"SafetyConfig.{field} = "):
        SafetyConfig(**{field: value})


def test_preset_rejects_unknown_safety_field() -> None:
    data = PRESETS["tiny"].to_dict()
    data["safety"]["gap"] = 2.0
    with pytest.raises(ValueError, match=r"SafetyConfig: unknown field\(s\) \['gap'\]"):
        Preset.from_dict(data)


def test_shield_needs_a_braking_action() -> None:
    with pytest.raises(ValueError, match="no braking action"):
        Shield(ScenarioConfig(accelerations=(0.0, 1.0)))


# -- the maths -------------------------------------------------------------------------------------
@pytest.mark.parametrize("v", [0.0, 0.3, 0.6, 0.61, 5.0, 13.37, 30.0])
def test_braking_distance_is_the_envs_step_by_step_stop(v: float) -> None:
    travelled, speed = 0.0, v
    while speed > 0:  # MergeEnv clips the acceleration so the speed ends at 0 in the last step
        nxt = max(speed - 6.0 * DT, 0.0)
        travelled += DT * (speed + nxt) / 2
        speed = nxt
    assert braking_distance(np.array(v), 6.0, DT) == pytest.approx(travelled, abs=1e-12)
    assert braking_distance(np.array(v), 6.0, DT) >= v * v / 12.0


def test_rss_margin_by_hand() -> None:
    # ego 20 m/s, leader 10 m/s, 30 m bumper gap, ego holds +1 m/s^2 for 0.1 s.
    gap, v, vl, a = 30.0, 20.0, 10.0, 1.0
    v1 = v + a * DT
    ego_step = DT * (v + v1) / 2
    lead_step = DT * (vl + vl - 9.0 * DT) / 2
    after = gap + lead_step - ego_step
    stopped = gap + vl**2 / 18.0 - ego_step - braking_distance(np.array(v1), 6.0, DT)
    got = rss_margin(gap, v, vl, a, dt=DT, v_max=30.0, ego_decel=6.0, lead_decel=9.0)
    assert got == pytest.approx(min(after, stopped))
    # The usual mistakes each give more room than the rule allows, so they would let unsafe actions
    # through: leaving out the reaction step, ignoring the leader's braking, or the ego's acceleration
    # during the reaction step.
    no_reaction = gap + vl**2 / 18.0 - v**2 / 12.0
    no_leader_braking = gap + 1e9 - ego_step - braking_distance(np.array(v1), 6.0, DT)
    no_reaction_accel = gap + vl**2 / 18.0 - DT * v - braking_distance(np.array(v), 6.0, DT)
    for wrong in (no_reaction, no_leader_braking, no_reaction_accel):
        assert wrong > got


def test_path_coordinate_on_both_roads() -> None:
    x = np.array([10.0, 150.0, 250.0, 180.0, 199.99])
    y = np.array([0.0, 3.2, 0.0, -20 * np.sin(np.radians(15)), -0.001])
    s = path_coordinate(x, y, 200.0)
    assert s[:3].tolist() == [10.0, 150.0, 250.0]
    assert s[3] == pytest.approx(200.0 - np.hypot(20.0, 20 * np.sin(np.radians(15))))
    assert s[4] == pytest.approx(199.99, abs=1e-4)  # continuous into lane 0


# -- the rule on hand-built states -----------------------------------------------------------------
def test_free_road_allows_everything_and_absent_rows_are_ignored() -> None:
    shield = Shield(CFG)
    obs = np.stack([obs_row((50.0, 0.0, 10.0, 0.0)), np.zeros(CFG.obs_dim, np.float32)])
    c = shield.check(obs)
    assert c.safe[0].all() and not c.safe[1].any()
    assert c.present.tolist() == [True, False] and not c.fallback.any()
    assert shield.allowed(obs).all()  # an absent row allows every action (a mask never empties)


def test_car_following_allows_exactly_the_actions_with_room() -> None:
    shield = Shield(CFG)
    ego, front = (100.0, 0.0, 15.0, 0.0), (125.0, 0.0, 5.0, 0.0)  # 20 m gap, closing at 10 m/s
    c = shield.check(obs_row(ego, front))
    want = rss_margin(20.0, 15.0, 5.0, ACC, dt=DT, v_max=CFG.v_max, ego_decel=6.0, lead_decel=9.0)
    assert c.front_margin == pytest.approx(want, abs=1e-4)  # float32 information states
    assert c.safe.tolist() == (want >= M).tolist()
    assert c.safe[0] and not c.safe[-1]  # braking allowed, full throttle not


def test_no_safe_action_falls_back_to_the_strongest_braking() -> None:
    shield = Shield(CFG)
    obs = obs_row(
        (100.0, 0.0, 20.0, 0.0), (106.5, 0.0, 0.0, 0.0)
    )  # 1.5 m behind a stopped car at 20 m/s
    c = shield.check(obs)
    assert c.fallback and not c.safe.any() and not c.front_ok
    allowed = safe_action_mask(obs, CFG)
    assert allowed.tolist() == [a == BRAKE for a in range(len(ACC))]


def _ramp_xy(d: float) -> tuple[float, float]:
    """Front bumper of a vehicle ``d`` m before the merge point on a straight 15-degree ramp."""
    ang = np.radians(CFG.ramp_angle)
    return CFG.merge_position - d * np.cos(ang), -d * np.sin(ang)


@pytest.mark.parametrize("seed", range(3))
def test_both_vehicles_agree_who_passes_first(seed: int) -> None:
    rng = np.random.default_rng(seed)
    shield = Shield(CFG)
    for _ in range(300):
        d_r, d_h = rng.uniform(0.5, 100.0, 2)
        v_r, v_h = rng.uniform(0.0, 30.0, 2)
        ramp = (*_ramp_xy(d_r), v_r, 0.0)
        highway = (CFG.merge_position - d_h, 0.0, v_h, 0.0)
        c = shield.check(np.stack([obs_row(ramp, opp=highway), obs_row(highway, opp=ramp)]))
        assert sorted(c.merge_role.tolist()) == [YIELDS, GOES_FIRST]


def test_merge_far_ahead_goes_first_and_the_other_yields_as_to_a_leader() -> None:
    shield = Shield(CFG)
    ramp = (*_ramp_xy(20.0), 10.0, 0.0)  # 20 m before the merge point
    highway = (
        CFG.merge_position - 60.0,
        0.0,
        10.0,
        0.0,
    )  # 60 m before it: 35 m behind in projection
    c = shield.check(np.stack([obs_row(ramp, opp=highway), obs_row(highway, opp=ramp)]))
    assert c.merge_role.tolist() == [GOES_FIRST, YIELDS]
    assert np.isinf(c.merge_margin[0]).all()
    gap = path_coordinate(*_ramp_xy(20.0), CFG.merge_position) - (CFG.merge_position - 60.0) - 5.0
    want = rss_margin(gap, 10.0, 10.0, ACC, dt=DT, v_max=CFG.v_max, ego_decel=6.0, lead_decel=9.0)
    assert c.merge_margin[1] == pytest.approx(want, abs=1e-3)


def test_merge_tie_goes_to_the_highway() -> None:
    shield = Shield(CFG)
    ramp = (*_ramp_xy(30.0), 10.0, 0.0)
    highway = (CFG.merge_position - 30.0, 0.0, 10.0, 0.0)  # side by side in projection, same speed
    c = shield.check(np.stack([obs_row(ramp, opp=highway), obs_row(highway, opp=ramp)]))
    assert c.merge_role.tolist() == [YIELDS, GOES_FIRST]
    assert c.fallback.tolist() == [True, False]  # the ramp vehicle cannot be behind yet: it brakes


def test_far_from_the_merge_the_vehicle_passing_second_may_still_accelerate() -> None:
    shield = Shield(CFG)
    ramp = (*_ramp_xy(90.0), 8.0, 0.0)  # 90 m before the merge point ...
    highway = (CFG.merge_position - 88.0, 0.0, 8.0, 0.0)  # ... beside a lane-0 vehicle
    c = shield.check(np.stack([obs_row(ramp, opp=highway), obs_row(highway, opp=ramp)]))
    assert c.merge_role[0] == YIELDS and (c.merge_margin[0] < M).all()  # cannot be behind it yet
    assert c.safe[0].all()  # but it can stop before the conflict zone whatever it does now
    near = (*_ramp_xy(36.0), 8.0, 0.0)  # close to the zone: only the actions that can still stop
    c = shield.check(obs_row(near, opp=(CFG.merge_position - 34.0, 0.0, 8.0, 0.0)))
    assert c.merge_role == YIELDS and c.safe[0] and not c.safe[-1]
    assert c.safe.tolist() == (c.stop_margin >= 0).tolist()


def test_passing_first_keeps_clear_of_a_vehicle_the_state_may_hide() -> None:
    # A lane-0 vehicle 40 m before the merge point, its opposite a slow merge-road vehicle 3 m behind
    # it: a second merge-road vehicle could be hidden just ahead of it.
    highway = (CFG.merge_position - 40.0, 0.0, 20.0, 0.0)
    ramp = (*_ramp_xy(43.0), 5.0, 0.0)
    guarded = Shield(CFG).check(obs_row(highway, opp=ramp))
    trusting = Shield(CFG, SafetyConfig(hidden_leader=False)).check(obs_row(highway, opp=ramp))
    assert guarded.merge_role == trusting.merge_role == GOES_FIRST
    assert trusting.safe.all() and np.isinf(trusting.merge_margin).all()
    assert not guarded.safe[-1] and (guarded.merge_margin < M).any()
    # With the opposite far behind nothing can hide between the ego and the merge point.
    far = (*_ramp_xy(95.0), 5.0, 0.0)
    assert Shield(CFG).check(obs_row(highway, opp=far)).safe.all()


def test_at_rest_side_by_side_the_vehicle_passing_first_may_creep_when_asked_to() -> None:
    # Both at rest level with each other at the start of the conflict zone: the tie goes to the highway
    # vehicle, whose hidden-vehicle guard allows no forward move (the standstill); with creep_speed > 0
    # the standstill convention lets it creep, and the merge-road vehicle still yields.
    d = SafetyConfig().conflict_zone
    highway = (CFG.merge_position - d, 0.0, 0.0, 0.0)
    ramp = (*_ramp_xy(d), 0.0, 0.0)
    creeping = Shield(CFG, SafetyConfig(creep_speed=5.0))
    c = creeping.check(np.stack([obs_row(highway, opp=ramp), obs_row(ramp, opp=highway)]))
    assert c.merge_role.tolist() == [GOES_FIRST, YIELDS]
    strict = Shield(CFG).check(obs_row(highway, opp=ramp))  # the default
    assert SafetyConfig().creep_speed == 0.0
    assert not strict.safe[ACC > 0].any() and not strict.creep.any()
    assert c.safe[0].all() and c.creep[0, ACC > 0].all()
    assert not c.safe[1, ACC > 0].any()  # the merge-road vehicle waits behind it
    # Moving at 8 m/s, or with the opposite vehicle moving, the convention does not apply.
    moving = creeping.check(obs_row((highway[0], 0.0, 8.0, 0.0), opp=(*ramp[:2], 0.0, 0.0)))
    assert not moving.creep.any()
    other_moves = creeping.check(obs_row(highway, opp=(*ramp[:2], 1.0, 0.0)))
    assert not other_moves.creep.any()
    # Nor can a vehicle creep past the merge point: it must still be able to stop before it.
    near = (CFG.merge_position - 0.1, 0.0, 1.5, 0.0)
    assert not creeping.check(obs_row(near, opp=(*_ramp_xy(0.1), 0.0, 0.0))).creep.any()


def test_past_the_merge_point_there_is_no_conflict() -> None:
    c = Shield(CFG).check(obs_row((205.0, 0.0, 10.0, 0.0), opp=(150.0, 0.0, 10.0, 0.0)))
    assert c.merge_role == NO_CONFLICT


# -- the wrapper -----------------------------------------------------------------------------------
class _Fixed:
    """A test policy that wants one action for every agent."""

    controller = "rl"

    def __init__(self, action: int, q: np.ndarray | None = None) -> None:
        self.name, self.action, self.q = "fixed", action, q

    def act(self, state):
        q = None if self.q is None else np.tile(self.q, (len(state.alive), 1))
        return Decision(np.where(state.acting, self.action, -1), q)

    def scenario(self, cfg):
        return cfg


def _queue() -> list[VehicleSpec]:
    """Two highway vehicles on lane 0, the second released fast behind the first (tiny preset: 4 slots)."""
    return [
        VehicleSpec(0, "HW", 0, 0.0, 7.0, 5.0),
        VehicleSpec(1, "HW", 0, 2.0, 10.0, 5.0),
        VehicleSpec(2, "HW", 1, 0.0, 7.0, 5.0),
        VehicleSpec(3, "HW", 1, 1.0, 7.0, 5.0),
    ]


def test_shielded_counts_and_replaces_unsafe_actions() -> None:
    policy = shielded(_Fixed(len(ACC) - 1), CFG, SafetyConfig(replacement="nearest"))
    env = MergeEnv(CFG, TINY.reward)
    try:
        changed, decisions = 0, 0
        for step in rollout(env, policy, 0, options={"vehicles": _queue()}):
            wanted, applied = step.decision.wanted, step.actions
            assert isinstance(step.decision, ShieldedDecision)
            assert (wanted == policy.last_wanted).all() and (applied == policy.last_applied).all()
            assert (step.decision.changed == (wanted != applied)).all()
            acting = step.state.acting
            decisions += int(acting.sum())
            changed += int((wanted != applied)[acting].sum())
            c = policy.last_check
            for i in np.flatnonzero(acting):  # every applied action is safe, or the fallback
                assert c.safe[i, applied[i]] or (c.fallback[i] and applied[i] == BRAKE)
                if c.safe[i, wanted[i]]:
                    assert applied[i] == wanted[i]
                elif not c.fallback[i]:  # nearest safe acceleration to +6: the highest safe one
                    assert applied[i] == np.flatnonzero(c.safe[i]).max()
        assert step.next.collisions == 0
    finally:
        env.close()
    st = policy.stats
    assert st.decisions == decisions and st.interventions == changed > 0
    assert st.intervention_rate == pytest.approx(changed / decisions)
    assert set(st.as_dict()) >= {
        "shield_interventions",
        "shield_fallbacks",
        "shield_intervention_rate",
    }


def test_q_replacement_takes_the_safe_action_of_highest_q() -> None:
    q = np.arange(len(ACC), dtype=float)[::-1].copy()  # prefers strong braking ...
    q[-1] = 100.0  # ... but most of all full throttle, which is unsafe behind a stopped car
    q[0] = -1.0  # and likes the strongest braking least
    obs = np.stack(
        [
            obs_row((100.0, 0.0, 10.0, 0.0), (115.0, 0.0, 0.0, 0.0)),  # 10 m behind a stopped car
            obs_row((300.0, 0.0, 10.0, 0.0)),  # free road
            obs_row((50.0, 0.0, 20.0, 0.0), (56.5, 0.0, 0.0, 0.0)),  # no safe action
        ]
    )
    state = SimpleNamespace(obs=obs, acting=np.array([True, True, True]))
    wanted = np.full(3, len(ACC) - 1)
    policy = ShieldedPolicy(_Fixed(len(ACC) - 1), CFG)
    c = policy.shield.check(obs)
    assert not c.safe[0, -1] and c.safe[0, 0] and c.safe[1].all() and c.fallback[2]
    out = policy.filter(state, wanted, np.tile(q, (3, 1)))
    best = np.flatnonzero(c.safe[0])[np.argmax(q[c.safe[0]])]
    assert out.tolist() == [best, len(ACC) - 1, BRAKE]
    near = ShieldedPolicy(_Fixed(0), CFG, SafetyConfig(replacement="nearest"))
    out = near.filter(state, wanted, np.tile(q, (3, 1)))  # Q-values ignored
    assert out.tolist() == [np.flatnonzero(c.safe[0]).max(), len(ACC) - 1, BRAKE]
    assert near.stats.decisions == 3 and near.stats.interventions == 2
    assert near.stats.fallbacks == near.stats.fallbacks_entry == 1  # its first decision
    assert policy.last_fallback.tolist() == [False, False, True]


def test_idm_passes_through_and_scenario_is_required_when_unknown() -> None:
    idm = make_policy("idm")
    assert shielded(idm) is idm
    with pytest.raises(ValueError, match="carries no scenario"):
        shielded(RandomPolicy(0))
    blind = shielded(make_policy("idm-blind", scenario=CFG))
    assert blind.shield.scenario == CFG and blind.name == "idm-blind-shield"
    learned = shielded(load_policy(policy_path("pa-qmix")))
    assert learned.shield.scenario == get_preset("small").scenario


# -- property tests on states from real episodes ---------------------------------------------------
def _transitions(backend: str, policies, seeds) -> list[tuple]:
    """(state, actions, next, check before, check after, fallback) over episodes of each policy."""
    shield = Shield(CFG)
    out = []
    for make in policies:
        policy = make()
        env = make_env(policy, CFG, TINY.reward, backend)
        try:
            for seed in seeds:
                for step in rollout(env, policy, seed):
                    c0 = getattr(policy, "last_check", None) or shield.check(step.state.obs)
                    out.append((step, c0, shield.check(step.next.obs)))
        finally:
            env.close()
    return out


POLICIES = (
    lambda: RandomPolicy(3),
    lambda: shielded(RandomPolicy(4), CFG),
    lambda: shielded(make_policy("idm-blind", scenario=CFG)),
    lambda: shielded(load_policy(policy_path("pa-qmix")), CFG),
)


@pytest.fixture(scope="module")
def sumo_steps() -> list[tuple]:
    return _transitions("sumo", POLICIES, range(3))


@pytest.mark.slow
def test_one_step_model_is_sumos(sumo_steps) -> None:
    """The shield's kinematics (speed clipped to [0, v_max], ballistic position) are SUMO's exactly, and
    every leader moved at least as far as its worst-case braking allows."""
    n = 0
    for step, _, _ in sumo_steps:
        s0, s1 = step.state, step.next
        for i in s0.slots:
            if not s1.snapshot.present[i]:
                continue
            v = s0.frame[i, 2]
            v1 = np.clip(v + ACC[step.actions[i]] * DT, 0.0, CFG.v_max)
            assert s1.frame[i, 2] == pytest.approx(v1, abs=1e-9)
            assert s1.snapshot.s[i] - s0.snapshot.s[i] == pytest.approx(DT * (v + v1) / 2, abs=1e-9)
            f = s0.front[i]
            if f >= 0 and s1.snapshot.present[f]:
                vf = s0.frame[f, 2]
                worst = (vf**2 - max(vf - 9.0 * DT, 0.0) ** 2) / 18.0
                assert s1.snapshot.s[f] - s0.snapshot.s[f] >= worst - 1e-9
            n += 1
    assert n > 1000


def _check_invariance(steps, tol: float) -> tuple[int, int]:
    """After every allowed (non-fallback) action, with the same front vehicle / the same virtual
    leader, braking still satisfies the rule in the state actually reached."""
    n_front = n_merge = 0
    for step, c0, c1 in steps:
        s0, s1 = step.state, step.next
        if s1.collisions:
            continue
        for i in s0.slots:
            a = step.actions[i]
            if not s1.alive[i] or not c0.safe[i, a]:
                continue
            if s0.front[i] >= 0 and s1.front[i] == s0.front[i]:
                assert c1.front_margin[i, BRAKE] >= M - tol, (step.state.t, i)
                n_front += 1
            same_pair = s1.opposite[i] == s0.opposite[i] >= 0
            if c0.stop_margin[i, a] >= 0 and same_pair:  # merge-safe by the conflict zone: still
                assert c1.stop_margin[i, BRAKE] >= -tol, (step.state.t, i)  # able to stop before it
                n_merge += 1
            elif same_pair and c0.merge_role[i] == YIELDS == c1.merge_role[i]:
                assert c1.merge_margin[i, BRAKE] >= M - tol, (step.state.t, i)  # still behind o
                n_merge += 1
            elif same_pair and c0.creep[i, a] and c1.merge_role[i] == GOES_FIRST:
                # crept past the hidden-vehicle guard: braking is still a creep (or plainly safe)
                ok = c1.creep[i, BRAKE] or c1.merge_margin[i, BRAKE] >= M - tol
                assert ok, (step.state.t, i)
                n_merge += 1
    return n_front, n_merge


@pytest.mark.slow
def test_allowed_actions_keep_the_rule_one_step_later_in_sumo(sumo_steps) -> None:
    n_front, n_merge = _check_invariance(sumo_steps, tol=1e-6)
    assert n_front > 500 and n_merge > 100


@pytest.mark.slow
def test_every_allowed_action_keeps_the_rule_under_the_worst_case(sumo_steps) -> None:
    """For every action the shield allows (not only the one taken), in the worst case it assumes (the
    leader brakes at 9 m/s^2 from now on) the state after the step leaves braking safe one step later."""
    shield = Shield(CFG)
    checked = 0
    for step, c0, _ in sumo_steps[::7]:
        obs = step.state.obs
        for i in step.state.slots:
            if step.state.front[i] < 0:
                continue
            ego, front, _ = shield.rows(obs[i])
            s_e = path_coordinate(ego[0], ego[1], CFG.merge_position)
            s_f = path_coordinate(front[0], front[1], CFG.merge_position)
            for a in np.flatnonzero(c0.safe[i]):
                v1 = np.clip(ego[2] + ACC[a] * DT, 0.0, CFG.v_max)
                vf1 = max(front[2] - 9.0 * DT, 0.0)
                s_e1 = s_e + DT * (ego[2] + v1) / 2
                s_f1 = s_f + (front[2] ** 2 - vf1**2) / 18.0
                nxt = obs_row(
                    (s_e1, 0.0, v1, ACC[a]), (s_f1, 0.0, vf1, -9.0)
                )  # along +x: the path coordinates themselves
                assert shield.check(nxt).front_margin[BRAKE] >= M - 1e-3
                checked += 1
    assert checked > 500


def _at_rest(steps) -> float:
    """The longest time (s) any vehicle of an episode's steps spent at rest."""
    rest = sum((st.next.frame[:, 2] < 0.1) & st.next.snapshot.present for st in steps)
    return float(rest.max()) * 0.1  # the small and tiny presets step 0.1 s


@pytest.mark.slow
def test_the_standstill_and_what_creeping_past_the_guard_costs() -> None:
    """small preset, ``idm-blind``, scenario 1000000: veh05 (merge road) and veh06 (lane 0) come to rest
    side by side at the conflict zone and, under the strict guard (the default), stand there for the rest
    of the episode; the standstill convention (creep_speed > 0) drives them through. But on highway-env's
    ramp the same convention lets a shipped policy creep into a vehicle its state hides (held-out
    scenario 10^9, PA-QMIX seed 3), which the strict guard avoids: why it is not the default."""
    small = get_preset("small")
    sc = small.scenario
    out = {}
    for creep in (0.0, 5.0):
        policy = shielded(
            make_policy("idm-blind", scenario=sc), safety=SafetyConfig(creep_speed=creep)
        )
        env = make_env(policy, sc, small.reward, "sumo")
        try:
            out[creep] = list(rollout(env, policy, 1_000_000))
        finally:
            env.close()
    for steps in out.values():
        assert sum(st.next.collisions for st in steps) == 0
    assert _at_rest(out[0.0]) > 15.0  # stood still from about 22 s to the end (40 s)
    assert _at_rest(out[5.0]) < 10.0
    last = out[5.0][-1].next.snapshot
    for i in (5, 6):  # arrived (left the network) or past the merge point
        assert not last.present[i] or last.s[i] > sc.merge_position, i
    collisions = {}
    for creep in (0.0, 5.0):
        policy = shielded(
            load_policy(policy_path("pa-qmix", seed=3).with_name("best.pt")),
            safety=SafetyConfig(creep_speed=creep),
        )
        env = make_env(policy, sc, small.reward, "highway-native")
        try:
            collisions[creep] = run_episode(env, policy, 1_000_000_000)["collisions"]
        finally:
            env.close()
    assert collisions == {0.0: 0, 5.0: 1}


@pytest.mark.slow
def test_random_under_the_shield_does_not_collide_in_sumo() -> None:
    policy = shielded(RandomPolicy(11), CFG)
    env = make_env(policy, CFG, TINY.reward, "sumo")
    try:
        rows = [run_episode(env, policy, 1_000_000_000 + k) for k in range(10)]
    finally:
        env.close()
    assert sum(r["collisions"] for r in rows) == 0
    unshielded = RandomPolicy(11)
    env = make_env(unshielded, CFG, TINY.reward, "sumo")
    try:  # the same scenarios crash without it, so the test can fail
        crashes = sum(
            run_episode(env, unshielded, 1_000_000_000 + k)["collisions"] for k in range(10)
        )
    finally:
        env.close()
    assert crashes > 0


@pytest.mark.slow
def test_random_under_the_shield_does_not_collide_in_highway_native() -> None:
    policy = shielded(RandomPolicy(12), CFG)
    env = make_env(policy, CFG, TINY.reward, "highway-native")
    try:
        rows = [run_episode(env, policy, 1_000_000_000 + k) for k in range(10)]
        steps = _transitions("highway-native", (lambda: shielded(RandomPolicy(13), CFG),), range(3))
    finally:
        env.close()
    assert sum(r["collisions"] for r in rows) == 0
    # highway-env integrates positions by explicit Euler sub-steps, not SUMO's ballistic update: a few
    # mm per step the model does not see, which min_gap absorbs.
    n_front, n_merge = _check_invariance(steps, tol=0.05)
    assert n_front > 100 and n_merge > 20
