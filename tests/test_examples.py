"""The examples end to end (tiny training preset, short episodes, one test task): minutes, not more;
their options are Hydra overrides of examples/configs/."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
COMMON = ["training=tiny", "episode_steps=25", "workers=1", "tasks=[s3_2-g1_1]"]


def run(script, run_dir, *extra, cwd=None):
    return subprocess.run([sys.executable, str(ROOT / "examples" / script), f"run_dir={run_dir}",
                           *COMMON, *extra], capture_output=True, text=True, timeout=900, cwd=cwd)


@pytest.fixture(scope="module")
def lfo_run(tmp_path_factory):
    run_dir, cwd = tmp_path_factory.mktemp("run"), tmp_path_factory.mktemp("cwd")
    return run_dir, run("meta_lfo.py", run_dir, cwd=cwd), cwd


def test_meta_lfo_end_to_end(lfo_run):
    run_dir, proc, cwd = lfo_run
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert list(cwd.iterdir()) == []  # Hydra wrote nothing where it ran (no outputs/, .hydra/, log file)
    assert "success before" in proc.stdout and "s3_2-g1_1" in proc.stdout
    results = json.loads((run_dir / "results.json").read_text())
    (task,) = results["tasks"]
    assert task["task"] == "s3_2-g1_1" and 0.0 <= task["after"] <= 1.0
    assert len(task["seeds"][0]["curve"]) == 2  # tiny preset: 2 meta-LfO iterations
    assert (run_dir / "success_vs_episodes.png").stat().st_size > 10_000
    assert (run_dir / "data" / "report.md").exists()
    # CSV logs beside each stage's checkpoints: the DT's, the hypernetwork's, the adaptation's
    for curve in ("checkpoints/pretrain-*/logs/scalars/pretrain/loss.csv",
                  "checkpoints/hypernet-*/logs/scalars/hypernet/loss.csv", "adapt/*/logs/scalars/meta_lfo-*/loss.csv"):
        assert list(run_dir.glob(curve)), curve


def test_rerun_is_a_noop_and_reproduces_the_table(lfo_run):
    run_dir, first, _ = lfo_run
    again = run("meta_lfo.py", run_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "resuming" in again.stderr and "iterations in" not in again.stderr
    table = lambda out: out[out.index("meta-LfO on"):]  # noqa: E731
    assert table(again.stdout) == table(first.stdout)


def test_meta_il_end_to_end(lfo_run):
    run_dir, _, _ = lfo_run  # reuses the data and the offline checkpoints
    assert not list(run_dir.rglob("events.out.tfevents*"))
    proc = run("meta_il.py", run_dir, "log.logger=tensorboard")  # the config's logger reaches the run
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((run_dir / "results_meta_il.json").read_text())
    assert results["tasks"][0]["task"] == "s3_2-g1_1"
    assert list(run_dir.rglob("events.out.tfevents*"))


def test_bad_options_fail_clearly(tmp_path):
    proc = run("meta_lfo.py", tmp_path, "suite=no-such-suite")
    assert proc.returncode != 0 and "unknown suite" in proc.stderr


def test_an_override_changes_a_setting_in_its_own_directory(lfo_run):
    run_dir, _, _ = lfo_run
    proc = run("meta_lfo.py", run_dir, "lfo.iterations=3", "lfo.eps=0.5")
    assert proc.returncode == 0, proc.stderr[-3000:]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["meta"]["config"]["lfo"]["eps"] == 0.5 and results["meta"]["training"] == "tiny"
    assert len(results["tasks"][0]["seeds"][0]["curve"]) == 3  # not the 2-iteration result reused
    assert len(list((run_dir / "adapt").glob("*/results.json"))) == 2  # the default's and this one


def test_unknown_settings_are_refused(tmp_path):
    proc = run("meta_lfo.py", tmp_path, "no_such_setting=1")
    assert proc.returncode != 0 and "Could not override 'no_such_setting'" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1  # one line, no traceback


def test_help_lists_every_key(tmp_path):
    proc = run("meta_lfo.py", tmp_path, "--help")
    assert proc.returncode == 0 and "lfo:" in proc.stdout and "greedy_episodes: 0" in proc.stdout
    assert "training=tiny" in proc.stdout and not (tmp_path / "data").exists()


@pytest.mark.parametrize("extra, message", [
    (["tasks=[s3_3-g1_1]"], "is a training task"), (["tasks=[s3_2-g1_1,s3_2-g1_1]"], "repeats"),
    (["tasks=[s9_9-g1_1]"], "unknown task"), (["budget=3"], "budget must be a positive multiple"),
    (["lfo.train_on=best"], "lfo.train_on must be one of"), (["model=nope"], "Could not find 'model/nope'")])
def test_bad_options_fail_before_any_work(tmp_path, extra, message):
    proc = run("meta_lfo.py", tmp_path, *[a for a in extra])
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not (tmp_path / "data").exists()  # refused before collection
