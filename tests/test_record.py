"""Recordings: a real tiny episode written to .rrd and read back with rerun's own reader.

The learned policy is a fresh (untrained) PA-QMIX network saved as a policy checkpoint: recording does
not depend on the weights, and training one would cost more than these tests together.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from rerun.chunk import RrdReader

from pamerge import record
from pamerge.analysis import relative_entropy
from pamerge.checkpoint import save_checkpoint
from pamerge.cli import main as cli_main
from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.nn import AgentQNetwork
from pamerge.policies import IDMPolicy, load_policy
from pamerge.record import (
    check_seed,
    read_entities,
    read_scalars,
    read_tensors,
    record_comparison,
    record_episode,
    show,
)
from pamerge.reward import TERMS

TINY = PRESETS["tiny"]
SEED = 3


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """The tiny network's forward passes are fastest, and least disturbed by other load, on one thread."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _save_policy(path: Path, scenario: ScenarioConfig | None = None, algo: str = "pa-qmix") -> Path:
    torch.manual_seed(0)
    preset = (
        TINY if scenario is None else type(TINY)(name="custom", scenario=scenario, model=TINY.model)
    )
    agent = AgentQNetwork(
        preset.model, preset.scenario.window, preset.scenario.n_actions, attention=algo == "pa-qmix"
    )
    save_checkpoint(
        path,
        {
            "algo": algo,
            "preset": preset.to_dict(),
            "seed": 0,
            "episodes": 0,
            "agent": agent.state_dict(),
            "mixer": {},
        },
    )
    return path


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory) -> Path:
    return _save_policy(tmp_path_factory.mktemp("ck") / "policy.pt")


def _plain_episode(policy, controller: str) -> dict:
    """The same episode without recording: steps, agents, vehicles and rewards, counted independently."""
    env = MergeEnv(TINY.scenario, TINY.reward, controller=controller)
    env.reset(seed=SEED)
    agents, vehicles, rewards = set(env.agents), set(env.agents), []
    while env.agents:  # the PettingZoo API, not the runner the recorder uses
        agents |= set(env.agents)
        acts = policy.act(env.last_state).actions
        _, r, _, _, _ = env.step(
            {} if acts is None else {a: int(acts[env.slot(a)]) for a in env.agents}
        )
        rewards.append(next(iter(r.values())))
        vehicles |= {
            env.possible_agents[i] for i in np.flatnonzero(env.last_state.snapshot.present)
        }
    env.close()
    return {
        "steps": len(rewards),
        "agents": agents,
        "vehicles": vehicles,
        "rewards": np.array(rewards),
    }


@pytest.fixture(scope="module")
def learned(checkpoint, tmp_path_factory) -> tuple[Path, dict, record.RecordingSummary]:
    out = tmp_path_factory.mktemp("rec") / "pa-qmix.rrd"
    policy = load_policy(checkpoint)
    env = MergeEnv(TINY.scenario, TINY.reward)
    try:
        summary = record_episode(policy, env, SEED, out)
    finally:
        env.close()
    return out, _plain_episode(policy, "rl"), summary


def test_recording_holds_road_vehicles_attention_q_and_rewards_over_every_step(learned):
    out, plain, summary = learned
    ents = read_entities(out)
    k = plain["steps"]
    assert summary.steps == k and summary.path == out and summary.bytes == out.stat().st_size
    assert ents["/map/road"].static and "LineStrips2D:strips" in ents["/map/road"].components
    assert {e.split("/")[3] for e in ents if e.startswith("/map/vehicles/")} == plain["vehicles"]
    for v in plain["vehicles"]:
        assert "Boxes2D:half_sizes" in ents[f"/map/vehicles/{v}"].components
    assert plain["agents"]
    for a in plain["agents"]:
        for part, comp in (
            ("attention/front", "Tensor:data"),
            ("attention/opposite", "Tensor:data"),
            ("attention/front", "Tensor:value_range"),
            ("q", "BarChart:values"),
            ("chosen", "BarChart:abscissa"),
            ("action", "Scalars:scalars"),
            ("command", "Scalars:scalars"),
            ("speed", "Scalars:scalars"),
        ):
            assert comp in ents[f"/agents/{a}/{part}"].components, (a, part)
    assert (
        ents["/map/legend/cars"].static and "Boxes2D:labels" in ents["/map/legend/cars"].components
    )
    for term in TERMS:
        assert np.array_equal(ents[f"/reward/terms/{term}"].steps, np.arange(1, k + 1))
    # the step timeline spans exactly the env steps: states 0..K, rewards of steps 1..K
    all_steps = np.concatenate([e.steps for e in ents.values()])
    assert all_steps.min() == 0 and all_steps.max() == k
    steps, total = read_scalars(out, "/reward/total")
    assert np.array_equal(steps, np.arange(1, k + 1)) and np.allclose(total, plain["rewards"])
    assert np.isclose(summary.reward, plain["rewards"].sum(), rtol=1e-6)
    assert (
        summary.trace is not None and summary.trace.steps == k
    )  # the episode itself, for analysis
    assert np.isclose(summary.trace.reward.sum(), summary.reward)
    assert RrdReader(out).blueprints(), "the layout travels in the file"


def test_the_viewer_loads_the_file(learned):
    """``rerun rrd verify`` (the viewer's loader) reads every chunk, the layout included."""
    exe = shutil.which("rerun", path=str(Path(sys.executable).parent)) or shutil.which("rerun")
    if exe is None:
        pytest.skip("the rerun executable is not installed")
    done = subprocess.run(
        [exe, "rrd", "verify", str(learned[0])], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0 and "verified without error" in done.stdout + done.stderr, (
        done.stderr[-2000:]
    )


def test_attention_read_back_is_one_distribution_per_query_and_head(learned):
    out, plain, summary = learned
    a = summary.focus_agent
    steps, att = read_tensors(out, f"/agents/{a}/attention/front")
    t = TINY.scenario.window + 1
    assert att.shape == (len(steps), TINY.model.n_heads, t, t)
    assert np.allclose(att.sum(-1), 1.0, atol=2e-3)  # stored as float16
    # received: weight minus uniform, only in the decisions that had a front vehicle to attend to
    s2, got = read_tensors(out, f"/agents/{a}/received/front", "BarChart:values")
    assert set(s2) <= set(steps) and len(s2) > 0
    at = np.searchsorted(steps, s2)
    assert np.allclose(got, att[at].mean(axis=(1, 2)) - 1 / t, atol=2e-3) and np.allclose(
        got.sum(1), 0, atol=1e-4
    )
    _, q = read_tensors(out, f"/agents/{a}/q", "BarChart:values")
    _, action = read_scalars(out, f"/agents/{a}/action")
    assert q.shape == (len(steps), TINY.scenario.n_actions) and np.array_equal(q.argmax(1), action)
    # the chosen action's bar: its Q-value, centred (left edge half a bar left of) on its acceleration
    _, chosen = read_tensors(out, f"/agents/{a}/chosen", "BarChart:values")
    _, left = read_tensors(out, f"/agents/{a}/chosen", "BarChart:abscissa")
    accel = np.asarray(TINY.scenario.accelerations)[action.astype(int)]
    assert np.allclose(chosen[:, 0], q.max(1)) and np.allclose(left[:, 0] + 0.4, accel)
    _, command = read_scalars(out, f"/agents/{a}/command")
    assert np.allclose(command, accel)
    # the colour range: centred on uniform, the same for every agent
    lo, hi = _static(out, f"/agents/{a}/attention/front", "Tensor:value_range")
    assert np.isclose((lo + hi) / 2, 1 / t) and hi > 1 / t


def test_idm_recording_from_the_cli_has_vehicles_and_rewards_but_no_attention(tmp_path, checkpoint):
    out = tmp_path / "idm.rrd"
    assert (
        cli_main(
            [
                "record",
                "--checkpoint",
                str(checkpoint),
                "--policy",
                "idm",
                "--seed",
                str(SEED),
                "--out",
                str(out),
            ]
        )
        == 0
    )
    plain = _plain_episode(IDMPolicy(), "idm")
    ents = read_entities(out)
    steps, _ = read_scalars(out, "/reward/total")
    assert len(steps) == plain["steps"]
    assert {e.split("/")[3] for e in ents if e.startswith("/map/vehicles/")} == plain["vehicles"]
    assert not any("attention" in e or e.endswith("/q") or e.endswith("/command") for e in ents)
    assert "/reward/total" in ents and all(f"/reward/terms/{t}" in ents for t in TERMS)
    assert (
        any(e.startswith("/map/neighbours/") for e in ents) and "/map" in ents
    )  # the zoom follows an agent


def test_comparison_puts_idm_and_the_policy_under_two_roots_of_one_file(tmp_path, checkpoint):
    out = tmp_path / "compare.rrd"
    idm, learned_ = record_comparison(checkpoint, SEED, out)
    assert (idm.policy, learned_.policy) == ("idm", "pa-qmix") and idm.path == learned_.path == out
    ents = read_entities(out)
    assert "/idm/reward/total" in ents and "/pa-qmix/reward/total" in ents
    assert any(e.startswith("/pa-qmix/agents/") and e.endswith("attention/front") for e in ents)
    assert not any(e.startswith("/idm/") and "attention" in e for e in ents)
    assert len(RrdReader(out).recordings()) == 1


def test_vqmix_and_random_log_only_what_they_have(tmp_path):
    vq = _save_policy(tmp_path / "vq.pt", algo="vqmix")
    assert _record(tmp_path / "vq.rrd", "--checkpoint", str(vq), "--seed", str(SEED)) == 0
    ents = read_entities(tmp_path / "vq.rrd")
    assert any(e.endswith("/q") for e in ents) and not any("attention" in e for e in ents)
    assert (
        _record(
            tmp_path / "random.rrd", "--policy", "random", "--preset", "tiny", "--seed", str(SEED)
        )
        == 0
    )
    ents = read_entities(tmp_path / "random.rrd")
    assert not any(e.endswith("/q") or "attention" in e for e in ents)
    assert any(e.endswith("/action") for e in ents) and "/reward/total" in ents


def test_show_streams_into_the_notebook_widget_without_a_browser(learned):
    viewer = show(learned[2], height=300)
    assert type(viewer).__name__ == "Viewer"


def _blueprint_column(path: Path, component: str) -> list:
    """Every value of ``component`` in the layout stored in a recording file."""
    reader = RrdReader(path)
    values = []
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch = chunk.to_record_batch()
        if component in batch.schema.names:
            values += [v for row in batch.column(component).to_pylist() for v in row or []]
    return values


def _view_origins(path: Path) -> list[str]:
    """The origins of the views of the layout stored in a recording file."""
    return _blueprint_column(path, "ViewBlueprint:space_origin")


def _static(path: Path, entity: str, component: str) -> list:
    """The static value of ``component`` at ``entity``."""
    for chunk in RrdReader(path).store().stream():
        if (
            chunk.entity_path == entity
            and chunk.is_static
            and component in chunk.to_record_batch().schema.names
        ):
            return chunk.to_record_batch().column(component).to_pylist()[0][0]
    raise AssertionError(f"no static {component} at {entity}")


def test_layout_opens_on_the_road_and_the_chosen_agents_views(tmp_path, checkpoint, learned):
    out, _, summary = learned
    origins = _view_origins(out)
    assert (
        "/map" in origins and "/" in origins
    )  # the whole road and the zoom (map moved to follow the agent)
    assert f"/agents/{summary.focus_agent}/attention/front" in origins
    assert (
        f"/agents/{summary.focus_agent}" in origins
    )  # received weights, Q-values and the chosen action
    assert summary.focus_agent in {f"veh{i:02d}" for i in range(TINY.scenario.n_vehicles)}
    compare = tmp_path / "compare.rrd"
    record_comparison(checkpoint, SEED, compare, focus_agent="veh02")
    origins = _view_origins(compare)
    assert {
        "/idm",
        "/idm/map",
        "/pa-qmix",
        "/pa-qmix/map",
        "/pa-qmix/agents/veh02/attention/opposite",
    } <= set(origins)


def test_the_focus_agent_is_the_one_on_the_road_longest_and_the_timeline_opens_on_it(learned):
    out, _, summary = learned
    ents = read_entities(out)
    decisions = {
        a: len(read_scalars(out, f"/agents/{a}/speed")[0])
        for a in {e.split("/")[2] for e in ents if e.startswith("/agents/")}
    }
    assert decisions[summary.focus_agent] == max(decisions.values())
    # the zoom follows it: map is moved by minus its centre at every state it is on the road
    steps, _ = read_scalars(out, f"/agents/{summary.focus_agent}/speed")
    assert set(steps) <= set(ents["/map"].steps)
    # the time panel selects its decisions and plays them (the viewer starts at the selection's start)
    selection = _blueprint_column(out, "TimePanelBlueprint:time_selection")
    assert len(selection) == 1, "the layout selects a time range"
    span_s = (selection[0]["max"] - selection[0]["min"]) / 1e9
    assert selection[0]["min"] > 0 and np.isclose(
        span_s, (steps[-1] - steps[0]) * TINY.scenario.step_length
    )
    assert _blueprint_column(out, "TimePanelBlueprint:play_state") == [2]  # 2 = playing


def test_heatmaps_open_on_the_least_uniform_head_of_the_decisions_with_that_neighbour(learned):
    out, _, summary = learned
    reader = RrdReader(out)
    origin, head = {}, {}
    for chunk in reader.store(store=reader.blueprints()[0]).stream():
        batch, path = chunk.to_record_batch(), chunk.entity_path
        if "ViewBlueprint:space_origin" in batch.schema.names:
            origin[path] = batch.column("ViewBlueprint:space_origin").to_pylist()[0][0]
        if "TensorSliceSelection:indices" in batch.schema.names:
            head[path.rsplit("/", 1)[0]] = batch.column("TensorSliceSelection:indices").to_pylist()[
                0
            ][0]["index"]
    assert len(head) == 2
    for view, h in head.items():
        enc = origin[view].rsplit("/", 1)[1]
        steps, att = read_tensors(out, origin[view])
        try:
            seen, _ = read_tensors(
                out, f"/agents/{summary.focus_agent}/received/{enc}", "BarChart:values"
            )
        except ValueError:  # the agent never had that neighbour: head 0
            assert h == 0
            continue
        entropy = relative_entropy(att[np.isin(steps, seen)]).mean(0)  # (H,), from float16 weights
        assert entropy[h] <= entropy.min() + 1e-3, (
            enc,
            h,
            entropy,
        )  # the file rounds: near-ties may swap


def test_collapsed_panels_and_split_reward_plots(learned):
    out, _, _ = learned
    states = _blueprint_column(out, "PanelBlueprint:state") + _blueprint_column(
        out, "TimePanelBlueprint:state"
    )
    assert len(states) == 3 and all(s == 2 for s in states), (
        states
    )  # blueprint, selection, time: 2 = collapsed
    names = _blueprint_column(out, "ViewBlueprint:display_name")
    assert any(n.startswith("large terms:") for n in names) and "small terms" in names, names


# -- bad input: a clear error before the episode, and no file left behind ------------------------------
@pytest.fixture
def no_episode(monkeypatch):
    def fail(*args, **kwargs):
        raise AssertionError("the episode ran although the input was bad")

    monkeypatch.setattr(record.writer, "trace_episode", fail)


def _record(out: Path, *argv: str) -> int:
    """``pamerge record --out OUT ARGV...``: the exit status."""
    return cli_main(["record", "--out", str(out), *argv])


def _refused(capsys, out: Path, argv: list[str], message: str) -> str:
    """``pamerge record`` exits 2 with a one-line error matching ``message``; returns the error."""
    assert _record(out, *argv) == 2
    err = capsys.readouterr().err
    assert re.search(message, err) and err.count("\n") == 1 and "Traceback" not in err, err
    return err


def test_missing_or_incompatible_checkpoints_are_refused_clearly(tmp_path, no_episode, capsys):
    out = tmp_path / "x.rrd"
    _refused(capsys, out, ["--checkpoint", str(tmp_path / "nope.pt")], "does not exist")
    _refused(capsys, out, [], "needs --checkpoint")
    other = _save_policy(
        tmp_path / "w5.pt", ScenarioConfig(n_vehicles=4, depart_max=10.0, max_steps=200, window=5)
    )
    _refused(capsys, out, ["--checkpoint", str(other), "--preset", "tiny"], "w = 5")
    broken = tmp_path / "broken.pt"
    broken.write_bytes(b"not a checkpoint")
    _refused(capsys, out, ["--checkpoint", str(broken)], "truncated or corrupted")
    assert not out.exists()


@pytest.mark.parametrize("seed", [-1, 2**64, 1.5, True, "3"])
def test_seed_out_of_range_names_the_value(tmp_path, seed, no_episode):
    with pytest.raises(ValueError, match=r"seed = .*\[0, 2\*\*64\)") as err:
        record_episode(IDMPolicy(), None, seed, tmp_path / "x.rrd")  # type: ignore[arg-type]
    assert repr(seed) in str(err.value) and not (tmp_path / "x.rrd").exists()
    assert check_seed(2**64 - 1) == 2**64 - 1


@pytest.mark.parametrize("seed", ["-1", str(2**64)])
def test_cli_seed_out_of_range_names_the_value(tmp_path, seed, no_episode, capsys):
    _refused(
        capsys,
        tmp_path / "x.rrd",
        ["--policy", "idm", "--seed", seed],
        rf"seed = {seed} is invalid",
    )


def test_unwritable_output_fails_before_the_episode(tmp_path, no_episode, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    for out, message in (
        (blocker / "x.rrd", "cannot write there"),
        (tmp_path, "end in .rrd"),
        (tmp_path / "x.txt", "end in .rrd"),
    ):
        _refused(capsys, out, ["--policy", "idm"], message)
    folder = tmp_path / "folder.rrd"
    folder.mkdir()
    _refused(capsys, folder, ["--policy", "idm"], "is a directory")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a_file", "folder.rrd"]
