"""Tests of pamerge.frames: an episode drawn by highway-env's graphics through MergeEnv.render, and GIFs."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from pamerge.config import PRESETS, ScenarioConfig
from pamerge.env import MergeEnv
from pamerge.frames import episode_frames, save_gif
from pamerge.policies import IDMPolicy, RandomPolicy

TINY = PRESETS["tiny"].scenario


@pytest.fixture(autouse=True)
def _headless(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")


@pytest.mark.parametrize("backend", ["highway", "highway-native"])
def test_episode_frames_are_the_env_drawn_at_the_chosen_steps(backend: str) -> None:
    env = MergeEnv(TINY, backend=backend, controller="idm")
    try:
        every, view = 25, (TINY.merge_position, -TINY.lane_width)
        frames = episode_frames(env, IDMPolicy(), seed=3, every=every, width=300, height=60)
        t_end = env.t
        # After the first decision, after every multiple of `every`, and after the last one.
        drawn = {1, t_end} | set(range(every, t_end + 1, every))
        assert len(frames) == len(drawn) and t_end > every
        assert all(f.shape == (60, 300, 3) and f.dtype == np.uint8 for f in frames)
        # The last frame is the env's final traffic, drawn by its public render; the traffic moved.
        np.testing.assert_array_equal(frames[-1], env.render(300, 60, 3.6, view))
        assert not np.array_equal(frames[0], frames[-1])
    finally:
        env.close()


def test_same_seed_same_frames() -> None:
    env = MergeEnv(ScenarioConfig(n_vehicles=3, depart_max=6.0, max_steps=60), backend="highway")
    try:
        a, b = (episode_frames(env, RandomPolicy(1), seed=5, width=200, height=50) for _ in "ab")
        assert len(a) == len(b) and all(np.array_equal(x, y) for x, y in zip(a, b))
    finally:
        env.close()


def test_sumo_and_bad_arguments_are_refused_before_an_episode() -> None:
    env = MergeEnv(TINY)  # SUMO: drawn by sumo-gui, not by highway-env
    try:
        assert env.render_mode is None
        with pytest.raises(ValueError, match="backend 'sumo' cannot be drawn by highway-env"):
            episode_frames(env, IDMPolicy(), seed=0)
        with pytest.raises(ValueError, match="backend 'sumo' cannot be drawn"):
            env.render()
        assert env.episode_seed is None  # nothing was started
    finally:
        env.close()
    env = MergeEnv(TINY, backend="highway", controller="idm")
    try:
        assert env.render_mode == "rgb_array"
        with pytest.raises(RuntimeError, match="call start"):
            env.render()  # nothing to draw before reset()
        for every in (0, 1.5, "3"):
            with pytest.raises(ValueError, match=f"every = {every!r} is invalid"):
                episode_frames(env, IDMPolicy(), seed=0, every=every)  # type: ignore[arg-type]
    finally:
        env.close()


def test_save_gif_writes_every_frame(tmp_path) -> None:
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 255, (20, 30, 3), dtype=np.uint8) for _ in range(4)]
    size = save_gif(frames, tmp_path / "x.gif", fps=5.0, colours=8)
    assert size == (tmp_path / "x.gif").stat().st_size > 0
    with Image.open(tmp_path / "x.gif") as gif:
        assert gif.n_frames == 4 and gif.size == (30, 20) and gif.info["duration"] == 200
    with pytest.raises(ValueError, match="no frames"):
        save_gif([], tmp_path / "y.gif")
