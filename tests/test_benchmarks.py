"""The training benchmark runs the real pieces and says which episodes it timed (no timing is asserted)."""

import sys

import pytest

from pamerge.cli import main
from pamerge.pretrained import run_dirs


def test_training_benchmark_times_a_trained_policy_and_splits_the_time(capsys):
    policy = run_dirs("pa-qmix")[3] / "best.pt"
    argv = list(sys.argv)
    assert (
        main(
            [
                "bench",
                "training",
                "--preset",
                "small",
                "--steps",
                "40",
                "--updates",
                "2",
                "--policy",
                str(policy),
            ]
        )
        == 0
    )
    assert sys.argv == argv  # the script's main(argv) is called: nothing is rewritten
    out = capsys.readouterr().out
    assert f"trained utility network from {policy}, epsilon 0.05" in out
    for part in (
        "environment (SUMO + states)",
        "inference (utility network)",
        "replay sampling",
        "gradient updates",
        "validation (greedy episodes)",
        "projected wall time, 80 episodes (min)",
        "projected wall time, --parallel (min)",
        "gradient updates/s (incl. sampling), previous",
        "gradient updates/s (incl. sampling), current",
        "s/episode previous",
    ):
        assert part in out, part
    side_by_side = out[out.index("side by side") :]
    assert "\nsmall   sequential" in side_by_side and "\nsmall   --parallel" in side_by_side


@pytest.mark.slow
def test_training_benchmark_projects_batched_acting(capsys):
    argv = ["bench", "training", "--preset", "tiny", "--steps", "60", "--updates", "2"]
    assert main([*argv, "--rounds", "1", "--envs", "2"]) == 0
    out = capsys.readouterr().out
    table = out[out.index("batched acting (--envs K)") :]
    assert "\ntiny      1 " in table and "\ntiny      2 " in table
    assert "--parallel --envs K (min)" in table and "idle env slots" in table


def test_training_benchmark_refuses_a_policy_of_another_algorithm(capsys):
    policy = run_dirs("pa-qmix")[0] / "best.pt"
    with pytest.raises(SystemExit, match="is a pa-qmix policy; this benchmark times --algo vqmix"):
        main(
            [
                "bench",
                "training",
                "--preset",
                "small",
                "--algo",
                "vqmix",
                "--steps",
                "10",
                "--policy",
                str(policy),
            ]
        )


@pytest.mark.slow
def test_exact_speedups_benchmark_checks_both_are_bit_identical(capsys):
    assert (
        main(
            [
                "bench",
                "exact",
                "--preset",
                "tiny",
                "--decisions",
                "5",
                "--updates",
                "2",
                "--rounds",
                "1",
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    assert out.count("bit-identical: True") == 2, out


def test_env_benchmark_prints_the_ratios_to_the_bare_loops_and_the_split(capsys):
    from pamerge.env import compiled_kernels

    args = ["bench", "env", "--preset", "tiny", "--skip-traci", "--steps", "30", "--repeats", "1"]
    try:  # the script run as __main__ ends in SystemExit(main())
        status = main([*args, "--split-steps", "30"])
    except SystemExit as done:
        status = done.code
    assert status in (0, None)
    out = capsys.readouterr().out
    path = "numba's compiled kernels" if compiled_kernels() else "numpy (numba not used)"
    assert f"the env's array work: {path}" in out
    for loop in ("bare libsumo", "bare subscribed", "MergeEnv step ", "MergeEnv step_slots"):
        assert f"\n{loop}" in out, loop
    assert "MergeEnv step / bare subscribed" in out
    assert "MergeEnv step_slots / bare subscribed" in out
    assert "target MergeEnv step <= 3x the bare subscribed loop (CPU):" in out
    split = out[out.index("where a step_slots goes") :]
    for part in (
        "SUMO step",
        "read",
        "neighbours",
        "information state",
        "reward",
        "metrics",
        "bookkeeping",
        "whole step",
    ):
        assert f"\n{part}" in split, part
