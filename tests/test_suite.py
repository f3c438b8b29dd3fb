"""The suite contract's command-line helpers: task lists spelled with spaces or commas."""

import pytest

from torchrl_hdt.envs.expert_quality import main as expert_quality_main
from torchrl_hdt.envs.suite import task_names


def test_task_names_split_commas_and_keep_order():
    assert task_names(["a,b", "c", "d,,e,"]) == ["a", "b", "c", "d", "e"]
    assert task_names([]) == []


def test_expert_quality_command_takes_either_spelling(capsys):
    """``--tasks a b`` and ``--tasks a,b`` score the same two tasks (one row each, then the mean)."""
    pytest.importorskip("torchrl_hdt.envs.pointmaze")
    base = ["--suite", "pointmaze", "--episodes", "1", "--option", "max_episode_steps=20", "--tasks"]
    printed = []
    for tasks in (["s3_3-g1_1", "s3_2-g1_1"], ["s3_3-g1_1,s3_2-g1_1"]):
        expert_quality_main([*base, *tasks])
        printed.append(capsys.readouterr().out)
    assert printed[0] == printed[1]
    rows = [line for line in printed[0].splitlines() if line.startswith("| s")]
    assert [r.split(" | ")[0] for r in rows] == ["| s3_3-g1_1", "| s3_2-g1_1"]
