"""Validation during training: the greedy policy on a fixed set of scenarios, and the kept best policy.

Every ``TrainConfig.validate_every`` episodes (and after the last one) training runs the current
utility network greedily (ε = 0, no exploration draws, so the training run itself is unchanged) on
the first ``TrainConfig.validation_episodes`` validation scenarios of :func:`pamerge.seeds.validation_seeds`
-- the same scenarios for every run and every check, disjoint from training and held-out evaluation
seeds. Each check is one row of ``validation.csv`` (:data:`VALIDATION_COLUMNS`: means over the
scenarios).

The best policy (``best.pt``) is chosen by :func:`better`: **a check whose mean speed is below
``v_min`` (vehicles standing: no collision because nobody drives) ranks below every check that drives;
then fewest collisions per episode, then the highest reward per episode; on a tie the earlier check
stays**. Collisions come first because the paper's question is safety; the reward breaks ties between
equally safe policies. The speed condition keeps a policy that stands still (no collision because nobody
drives) from winning over every later policy that drives.

Whether a run *settled* is judged by :func:`settled` on its ``validation.csv`` (:data:`SETTLED_RULE`):
over the checks of the last 20% of training, the mean collisions per episode is at most 0.2 and no
single check exceeds 0.4. With 5 validation scenarios a check is a coarse measure (steps of 0.2), so
the rule asks for a low mean and no relapse, not for zero.

With ``TrainConfig.snapshot_every`` the :class:`Validator` also keeps the greedy weights every that many
episodes as a policy file in the run's ``snapshots/`` folder (:func:`pamerge.run_folder.snapshot_name`),
so that ``pamerge diagnose`` can evaluate successive policies of one run on held-out scenarios.
"""

from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from pamerge.checkpoint import save_checkpoint
from pamerge.decision import Policy
from pamerge.env import MergeEnv
from pamerge.run_folder import (
    BEST,
    SNAPSHOTS,
    VALIDATION_COLUMNS,
    RunConfig,
    policy_payload,
    read_csv,
    snapshot_name,
    write_csv,
    write_validation,
)
from pamerge.runner import run_episode
from pamerge.safety import shielded
from pamerge.seeds import validation_seeds

if TYPE_CHECKING:
    from pamerge.qmix import QMixLearner
    from pamerge.run_folder import Resumed

__all__ = [
    "VALIDATION_COLUMNS",
    "BEST_RULE",
    "SETTLED_RULE",
    "Validator",
    "validate",
    "better",
    "settled",
    "write_csv",
    "read_csv",
]

# VALIDATION_COLUMNS, read_csv and write_csv live in pamerge.run_folder (the run folder's layout); they
# are importable from here too, as before.

BEST_RULE = (
    "checks with mean speed below v_min rank last; then fewest validation collisions per episode, "
    "then highest validation reward; ties keep the earlier"
)
"""How ``best.pt`` is chosen (also stored in it)."""


def validate(env: MergeEnv, policy: Policy, seeds: Sequence[int], episode: int) -> dict[str, float]:
    """Run ``policy`` once on each scenario of ``seeds``; one ``validation.csv`` row (means over them)."""
    start = time.perf_counter()
    runs = [run_episode(env, policy, s) for s in seeds]
    row: dict[str, float] = {"episode": episode, "scenarios": len(runs)}
    for key in VALIDATION_COLUMNS[2:-1]:
        row[key] = float(np.mean([m[key] for m in runs]))
    row["seconds"] = round(time.perf_counter() - start, 3)
    return row


def better(row: Mapping[str, Any], best: Mapping[str, Any] | None, min_speed: float = 0.0) -> bool:
    """Whether validation ``row`` beats ``best`` (None: nothing yet) under :data:`BEST_RULE`.

    ``min_speed`` is ``v_min`` (m/s): a check whose ``mean_speed`` is below it only beats another such
    check. A ``row`` or ``best`` without ``mean_speed`` (a ``best`` written before the rule had it) counts as driving.
    """
    if best is None:
        return True
    drives = float(row.get("mean_speed", min_speed)) >= min_speed
    best_drives = float(best.get("mean_speed", min_speed)) >= min_speed
    if drives != best_drives:
        return drives
    c, c_best = float(row["collisions"]), float(best["collisions"])
    return c < c_best or (c == c_best and float(row["reward"]) > float(best["reward"]))


SETTLED_RULE = (
    "over the validation checks of the last 20% of training: mean collisions per episode <= 0.2 "
    "and no check above 0.4"
)
"""When a run counts as settled (see :func:`settled`)."""


def settled(
    rows: Sequence[Mapping[str, Any]],
    episodes: int,
    *,
    fraction: float = 0.2,
    mean_max: float = 0.2,
    check_max: float = 0.4,
) -> dict[str, Any]:
    """Judge ``validation.csv`` ``rows`` of a run of ``episodes`` under :data:`SETTLED_RULE`.

    Returns ``{"checks": [collisions of each late check], "mean", "max", "settled"}``; the late checks
    are those after episode ``(1 - fraction) * episodes``. No late check raises ``ValueError``.
    """
    late = [float(r["collisions"]) for r in rows if int(r["episode"]) > (1.0 - fraction) * episodes]
    if not late:
        raise ValueError(
            f"no validation check after episode {(1.0 - fraction) * episodes:g} of {episodes}; "
            f"validate more often (TrainConfig.validate_every)"
        )
    mean, worst = float(np.mean(late)), max(late)
    return {
        "checks": late,
        "mean": mean,
        "max": worst,
        "settled": bool(mean <= mean_max and worst <= check_max),
    }


class Validator:
    """The validation of one training run, for either schedule: :func:`validate` after the episodes
    :meth:`due` says, one ``validation.csv`` row per check, and ``best.pt`` kept by :func:`better`; and
    the run's snapshots (``TrainConfig.snapshot_every``), taken at the same point of the loop.

    The greedy policy shares the learner's utility network (so a check sees the weights of now) and
    acts with ε = 0, drawing nothing from the run's generator: validating leaves the run unchanged.
    ``rows`` and ``best`` continue those of ``resumed``, a resumed run.
    """

    def __init__(
        self,
        folder: Path | str,
        run: RunConfig,
        env: MergeEnv,
        learner: QMixLearner,
        total: int,
        resumed: Resumed | None = None,
    ) -> None:
        from pamerge.policies import QMIXPolicy

        tc = run.preset.train
        self.folder, self.run, self.env, self.learner, self.total = (
            Path(folder),
            run,
            env,
            learner,
            total,
        )
        self.seeds = validation_seeds(tc.validation_episodes)
        self.every, self.v_min = tc.validate_every, run.preset.scenario.v_min
        self.snapshot_every = tc.snapshot_every
        self.rows: list[Mapping[str, Any]] = list(resumed.validation_rows) if resumed else []
        self.best: dict[str, Any] | None = resumed.best if resumed else None
        self.greedy = QMIXPolicy(learner.agent, run.algo, run.preset)  # puts the network in eval()
        if run.preset.safety.enabled:  # a run trained with the shield is checked with it
            self.greedy = shielded(self.greedy, run.preset.scenario, run.preset.safety)
        learner.agent.train()

    def validation_due(self, done: int) -> bool:
        """Whether a validation check follows once ``done`` training episodes are done."""
        return bool(self.seeds) and (done % self.every == 0 or done == self.total)

    def snapshot_due(self, done: int) -> bool:
        """Whether a snapshot is kept once ``done`` training episodes are done."""
        return self.snapshot_every > 0 and done % self.snapshot_every == 0

    def due(self, done: int) -> bool:
        """Whether a check (validation or snapshot) follows once ``done`` training episodes are done
        (and their updates)."""
        return self.validation_due(done) or self.snapshot_due(done)

    def check(self, done: int) -> dict[str, float] | None:
        """After ``done`` episodes: keep the snapshot if one is due, and validate the weights of now if
        due (write the row, and ``best.pt`` if better); returns the row (None without a check)."""
        if self.snapshot_due(done):
            payload = policy_payload(
                self.run, self.learner.agent, self.learner.mixer, done, "snapshot"
            )
            (self.folder / SNAPSHOTS).mkdir(exist_ok=True)
            save_checkpoint(self.folder / SNAPSHOTS / snapshot_name(done), payload)
        if not self.validation_due(done):
            return None
        row = validate(self.env, self.greedy, self.seeds, done)
        self.learner.agent.train()
        self.rows.append(row)
        write_validation(self.folder, self.rows)
        if better(row, self.best, self.v_min):
            self.best = {
                "episode": done,
                "collisions": row["collisions"],
                "reward": row["reward"],
                "mean_speed": row["mean_speed"],
            }
            payload = policy_payload(
                self.run,
                self.learner.agent,
                self.learner.mixer,
                done,
                "best",
                rule=BEST_RULE,
                validation=row,
            )
            save_checkpoint(self.folder / BEST, payload)
        return row
