"""The main job, ``pamerge demo`` (``make demo``): train PA-QMIX and VQMIX, evaluate them beside IDM and
random on held-out scenarios, write the figures and a summary, and place the run among the shipped seeds.

Into ``out``: one run folder per algorithm (``<algo>-seed<k>/``, resumed if a previous demo was
interrupted), ``training_curves.png/.svg``, ``evaluation.json``, ``evaluation.png/.svg`` and
``summary.md``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from pamerge.algorithms import ALGOS
from pamerge.checkpoint import check_writable_dir
from pamerge.config import get_preset
from pamerge.run_folder import CHECKPOINT, POLICY

__all__ = ["demo", "among_shipped"]


def demo(
    out: Path | str = "runs/demo",
    preset: str = "small",
    *,
    episodes: int | None = None,
    eval_episodes: int = 50,
    seed: int = 0,
    report: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run the demo into ``out`` with the ``preset`` named; returns the evaluation result.

    ``episodes`` overrides the preset's training episodes; ``eval_episodes`` held-out scenarios per
    policy (two worker processes); ``report`` receives the progress lines and the summary table.
    """
    from pamerge.evaluate import PolicySpec, check_episodes, evaluate, write_json
    from pamerge.plots import evaluation_comparison, summary_table, training_curves
    from pamerge.train import train

    check_episodes(eval_episodes, "--eval-episodes")  # before the training, not after it
    config, out = get_preset(preset), check_writable_dir(out, "--out")
    t0 = time.perf_counter()
    runs = {}
    for algo in ALGOS:
        run = out / f"{algo}-seed{seed}"
        resume = (run / CHECKPOINT).exists()
        report(
            f"[demo] training {algo} ({preset} preset, seed {seed}){' - resuming' if resume else ''}"
        )
        train(config, algo, seed, run, resume=resume, episodes=episodes)
        runs[algo] = [run]
    training_curves(runs, out / "training_curves")
    specs = [
        PolicySpec("pa-qmix", str(runs["pa-qmix"][0] / POLICY)),
        PolicySpec("vqmix", str(runs["vqmix"][0] / POLICY)),
        PolicySpec("idm"),
        PolicySpec("random"),
    ]
    report(f"[demo] evaluating on {eval_episodes} held-out seeds")
    result = evaluate(specs, config, eval_episodes, workers=2)
    write_json(result, out / "evaluation.json")
    evaluation_comparison(result, out=out / "evaluation")
    table = summary_table(result)
    (out / "summary.md").write_text(
        f"# pamerge demo ({preset} preset, training seed {seed}, "
        f"{eval_episodes} held-out episodes)\n\n{table}\n"
    )
    report(table)
    report(among_shipped(result, preset, seed))
    report(f"[demo] done in {time.perf_counter() - t0:.0f} s; figures and summary.md in {out}")
    return result


def among_shipped(result: Mapping[str, Any], preset: str, seed: int) -> str:
    """Where the demo's training seed falls among the shipped seeds (their ``policy.pt``, on the same
    held-out scenarios): a demo run is one more draw from the seed distribution, exact only on the CPU
    type that made the shipped runs."""
    from pamerge.pretrained import load_evaluation
    from pamerge.stats import place_among, shipped_seed_values

    try:
        shipped = load_evaluation(preset)
    except (ValueError, OSError):
        return f"[demo] no shipped {preset!r} results to compare this seed with"
    lines = [
        f"[demo] this run (training seed {seed}) among the shipped {preset!r} training seeds, "
        f"collisions per episode of policy.pt on the same held-out scenarios:"
    ]
    for algo in ALGOS:
        rows = result["episodes"].get(algo, [])
        if not rows:
            continue
        scenarios = [int(r["seed"]) for r in rows]
        others = shipped_seed_values(shipped, f"{algo}-final", "collisions", scenarios)
        mine = float(sum(float(r["collisions"]) for r in rows) / len(rows))
        where = (
            place_among(mine, list(others.values()))
            if others
            else f"{mine:.3g} (no shipped seeds on these scenarios)"
        )
        lines.append(f"  {algo:<8} {where}")
    return "\n".join(lines)
