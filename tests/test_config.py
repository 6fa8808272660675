"""Tests of pamerge.config: the paper's numbers as defaults, and bad values failing with the field's name."""

from __future__ import annotations

import dataclasses
import math

import pytest

from pamerge import make_env
from pamerge.config import (
    ACCELERATIONS,
    PRESETS,
    ModelConfig,
    Preset,
    RewardWeights,
    ScenarioConfig,
    TrainConfig,
    get_preset,
)
from pamerge.env import MergeEnv


# -- the paper's numbers ---------------------------------------------------------------------------
def test_scenario_defaults_are_table_ii_and_geometry() -> None:
    cfg = ScenarioConfig()
    assert cfg.n_vehicles == 16 and cfg.p_ramp == 0.5 and cfg.depart_max == 100.0
    assert cfg.v0_highway == (7.0, 10.0) and cfg.v0_ramp == (4.0, 8.0) and cfg.vehicle_length == 5.0
    assert cfg.highway_length == 400.0 and cfg.highway_lanes == 2 and cfg.ramp_length == 100.0
    assert cfg.window == 9 and cfg.step_length == 0.1 and cfg.max_steps == 1000
    assert cfg.accelerations == ACCELERATIONS == (-6.0, -3.0, -2.0, -1.0, 0.0, 1.0, 2.0, 3.0, 6.0)
    assert cfg.n_actions == 9
    assert cfg.obs_dim == 84 == 4 + 8 * (9 + 1)
    assert cfg.state_dim == 16 * 84


def test_reward_defaults_are_table_iii() -> None:
    w = RewardWeights()
    assert (
        w.collision,
        w.flow_highway,
        w.flow_merging,
        w.waiting,
        w.goal,
        w.velocity,
        w.efficiency,
        w.comfort,
    ) == (40.0, 0.5, 0.9, 1.0, 1.0, 3.0, 0.00001, 0.01)


def test_train_defaults_are_table_i() -> None:
    t = TrainConfig()
    assert (t.episodes, t.batch_size, t.gamma, t.lr) == (1000, 256, 0.99, 1e-4)
    assert (t.eps_start, t.eps_min, t.eps_decay) == (1.0, 0.05, 0.99)
    assert t.target_update_episodes == 4 and t.buffer_size == 1_000_000


def test_obs_dim_follows_window() -> None:
    assert ScenarioConfig(window=1).obs_dim == 20
    assert ScenarioConfig(window=4, n_vehicles=3).state_dim == 3 * 44


def test_configs_are_frozen() -> None:
    with pytest.raises(dataclasses.FrozenInstanceError):
        ScenarioConfig().n_vehicles = 3  # type: ignore[misc]


def test_presets() -> None:
    assert set(PRESETS) == {"tiny", "small", "paper", "paper-table1"}
    assert get_preset("paper").scenario == ScenarioConfig()
    # paper-table1 is the paper preset with Table I's constant learning rate, and nothing else changed
    paper, table1 = get_preset("paper"), get_preset("paper-table1")
    assert (paper.train.lr, paper.train.lr_decay_to, table1.train.lr_decay_to) == (1e-4, 0.1, 1.0)
    assert dataclasses.replace(table1.train, lr_decay_to=0.1) == paper.train
    assert (table1.scenario, table1.reward, table1.model) == (
        paper.scenario,
        paper.reward,
        paper.model,
    )
    assert get_preset("tiny").scenario.n_vehicles < get_preset("small").scenario.n_vehicles <= 16
    with pytest.raises(ValueError, match="unknown preset 'huge'.*paper.*small.*tiny"):
        get_preset("huge")
    with pytest.raises(ValueError, match="unknown preset"):
        make_env("sumo", "huge")


def test_preset_dict_round_trip() -> None:
    p = get_preset("tiny")
    assert Preset.from_dict(p.to_dict()) == p
    data = p.to_dict()
    data["scenario"]["n_vehicle"] = 3  # a typo must not be ignored
    with pytest.raises(ValueError, match="ScenarioConfig: unknown field.*n_vehicle"):
        Preset.from_dict(data)


# -- bad values name the field ---------------------------------------------------------------------
@pytest.mark.parametrize(
    "field, value",
    [
        ("n_vehicles", 0),
        ("n_vehicles", -3),
        ("n_vehicles", 2.0),
        ("n_vehicles", True),
        ("highway_length", -400.0),
        ("ramp_length", -1.0),
        ("ramp_length", 0.0),
        ("vehicle_length", -5.0),
        ("lane_width", 0.0),
        ("depart_max", -1.0),
        ("step_length", 0.0),
        ("window", -1),
        ("window", 1.5),
        ("max_steps", 0),
        ("highway_lanes", 0),
        ("p_ramp", 1.5),
        ("p_ramp", math.nan),
        ("v_desired", math.nan),
        ("highway_length", math.inf),
        ("v0_highway", (10.0, 7.0)),
        ("v0_ramp", (-1.0, 4.0)),
        ("v0_ramp", (4.0,)),
        ("v0_highway", (7.0, math.nan)),
        ("accelerations", ()),
        ("merge_position", 0.0),
        ("merge_position", 400.0),
        ("ramp_angle", 90.0),
        ("v_max", 12.0),  # below the top initial speed and v_desired
        ("ramp_length", 250.0),  # does not fit before the merge point
    ],
)
def test_bad_scenario_value_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"ScenarioConfig\.{field} = "):
        ScenarioConfig(**{field: value})


@pytest.mark.parametrize(
    "field, value", [("collision", -40.0), ("comfort", math.nan), ("goal", "1")]
)
def test_bad_reward_weight_names_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"RewardWeights\.{field} = "):
        RewardWeights(**{field: value})


@pytest.mark.parametrize(
    "kind, field, value",
    [
        (TrainConfig, "gamma", 1.5),
        (TrainConfig, "batch_size", 0),
        (TrainConfig, "lr", -1e-4),
        (TrainConfig, "eps_min", 1.1),
        (TrainConfig, "lr", math.nan),
        (ModelConfig, "n_heads", 3),
        (ModelConfig, "d_model", 0),
        (ModelConfig, "feature_scale", (1.0, 0.0, 1.0, 1.0)),
    ],
)
def test_bad_train_and_model_values_name_the_field(kind: type, field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"{kind.__name__}\.{field} = "):
        kind(**{field: value})


def test_eps_min_above_start_is_rejected() -> None:
    with pytest.raises(ValueError, match="eps_min"):
        TrainConfig(eps_start=0.1, eps_min=0.2)


@pytest.mark.parametrize(
    "accelerations, message",
    [
        (
            ("a", "b"),
            "ScenarioConfig.accelerations = ('a', 'b') is invalid: must be a non-empty tuple of numbers",
        ),
        ((True, False), "ScenarioConfig.accelerations = (True, False) is invalid"),
        ((0.0, math.nan), "must be a finite number"),
    ],
    ids=["strings", "bools", "NaN"],
)
def test_bad_accelerations_are_refused_with_the_value_named(accelerations, message: str) -> None:
    with pytest.raises(ValueError) as info:
        ScenarioConfig(accelerations=accelerations)
    assert message in str(info.value)


CROSS_CASES = [
    # (settings that would train nothing or fail late, the error naming the field and what is allowed)
    (
        lambda: TrainConfig(buffer_size=10, learning_starts=64),  # 0 updates, exit 0
        "TrainConfig.buffer_size = 10 is invalid: must be > learning_starts = 64",
    ),
    (
        lambda: TrainConfig(buffer_size=64, learning_starts=64),  # holds 63 transitions at most
        "TrainConfig.buffer_size = 64 is invalid: must be > learning_starts = 64",
    ),
    (
        lambda: TrainConfig(buffer_size=1, learning_starts=0),  # failed later, naming `capacity`
        "TrainConfig.buffer_size = 1 is invalid: must be > learning_starts = 0 (and >= 2)",
    ),
    (
        lambda: ScenarioConfig(window=0),  # failed in the attention statistics
        "ScenarioConfig.window = 0 is invalid: must be an integer in [1, 1000]",
    ),
    (
        lambda: ScenarioConfig(v_min=100),
        "ScenarioConfig.v_min = 100 is invalid: must be below v_max = 30.0 m/s",
    ),
    (
        lambda: ScenarioConfig(v_min=30.0, v_max=30.0),
        "ScenarioConfig.v_min = 30.0 is invalid: must be below v_max",
    ),
    (
        lambda: ScenarioConfig(depart_max=1000.0, max_steps=200),  # every episode empty, exit 0
        "ScenarioConfig.depart_max = 1000.0 is invalid: must be <= the episode's length max_steps * "
        "step_length = 20 s",
    ),
    (
        lambda: Preset.from_dict({"scenario": {"depart_max": 50.0, "max_steps": 400}}),  # --set
        "ScenarioConfig.depart_max = 50.0 is invalid",
    ),
]


@pytest.mark.parametrize("build, message", CROSS_CASES)
def test_settings_that_train_nothing_are_refused_naming_the_field(build, message: str) -> None:
    with pytest.raises(ValueError) as info:
        build()
    assert message in str(info.value)


def test_the_cross_checks_accept_their_limits_and_every_preset() -> None:
    assert TrainConfig(buffer_size=65, learning_starts=64).buffer_size == 65
    assert TrainConfig(buffer_size=2, learning_starts=0).buffer_size == 2
    assert ScenarioConfig(window=1).window == 1
    assert ScenarioConfig(depart_max=100.0, max_steps=1000).depart_max == 100.0  # the paper: equal
    for p in PRESETS.values():
        assert Preset.from_dict(p.to_dict()) == p


# -- bad environment arguments ---------------------------------------------------------------------
def test_unknown_backend_controller_connection() -> None:
    with pytest.raises(ValueError, match="backend = 'carla' is invalid.*sumo.*highway"):
        MergeEnv(backend="carla")
    with pytest.raises(ValueError, match="controller = 'human' is invalid"):
        MergeEnv(controller="human")
    with pytest.raises(ValueError, match="connection = 'tcp' is invalid"):
        MergeEnv(connection="tcp")
    with pytest.raises(ValueError, match="gui=True is only available with backend='sumo'"):
        MergeEnv(backend="highway", gui=True)


@pytest.mark.parametrize("seed", [-1, 2**64, 1.5, "7", True, [3]])
def test_bad_seed_is_rejected_before_sumo_starts(seed: object) -> None:
    env = MergeEnv(get_preset("tiny").scenario)
    with pytest.raises(ValueError, match="seed = .* is invalid"):
        env.reset(seed=seed)  # type: ignore[arg-type]
    env.close()


def test_gui_without_display_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="gui=True needs sumo-gui and a display.*DISPLAY"):
        MergeEnv(get_preset("tiny").scenario, gui=True)
