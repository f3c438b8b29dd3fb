"""Bad input and damaged state are refused at once with a message naming them and what to do."""
import os
import signal
import subprocess
import sys
from types import SimpleNamespace

import pytest
import torch
from tensordict import TensorDict

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset, compute_stats, episode_layout, write_task
from torchrl_hdt.io import write_json
from torchrl_hdt.envs.suite import get_suite
from torchrl_hdt.lock import lock_directory
from torchrl_hdt.train import demo_without_actions, get_training_preset
from torchrl_hdt.train.pipeline import adaptation_tasks, run_main, suite_kwargs
from torchrl_hdt.train.runner import run_adaptation

TINY = get_training_preset("tiny")


@pytest.mark.parametrize("changes, name", [
    (dict(lfo=dict(train_on="best")), "lfo.train_on"),
    (dict(lfo=dict(imitate_exploration="sometimes")), "lfo.imitate_exploration"),
    (dict(lfo=dict(eps=1.5)), "lfo.eps"), (dict(lfo=dict(eps=-0.1)), "lfo.eps"), (dict(context=0), "context"),
    (dict(autocast="maybe"), "autocast"), (dict(lfo=dict(greedy_episodes=2)), "lfo.greedy_episodes"),
    (dict(lfo=dict(train_on="improving", greedy_episodes=0)), "lfo.greedy_episodes"),
    (dict(lfo=dict(top_fraction=0.0)), "lfo.top_fraction"), (dict(data=dict(validation_tasks=-3)), "data.validation_tasks"),
    (dict(eval=dict(episodes=0)), "eval.episodes"), (dict(lfo=dict(iterations=-1)), "lfo.iterations"),
    (dict(offline=dict(batch_per_task=0)), "offline.batch_per_task"), (dict(log=dict(logger="visdom")), "log.logger"),
    (dict(il=dict(lr="fast")), "il.lr takes a float")])
def test_config_refuses_bad_settings(changes, name):
    with pytest.raises(ValueError, match=name):
        TINY.replace(**changes)


@pytest.mark.parametrize("kwargs, match", [
    (dict(goal_observable="no"), "goal_observable"), (dict(max_episode_steps=-5), "max_episode_steps"),
    (dict(colour="red"), "does not take")])
def test_suite_refuses_bad_options(kwargs, match):
    with pytest.raises(ValueError, match=match):
        get_suite("pointmaze", **kwargs)


@pytest.mark.parametrize("kwargs, match", [(dict(noise=-0.1), "noise"), (dict(noise=float("nan")), "noise"),
                                           (dict(workers=0), "workers"), (dict(seed=-1), "seed"),
                                           (dict(episodes=0), "episodes")])
def test_collect_refuses_bad_options(tmp_path, kwargs, match):
    with pytest.raises(ValueError, match=match):
        collect("pointmaze", tmp_path / "d", **({"episodes": 1} | kwargs), progress=False)
    assert not (tmp_path / "d").exists()


@pytest.mark.parametrize("value", ["{goal_observable: false}", [1, 2]])
def test_suite_kwargs_option(value):
    with pytest.raises(ValueError, match="suite_kwargs must be a mapping"):
        suite_kwargs(SimpleNamespace(suite_kwargs=value, episode_steps=0))
    with pytest.raises(ValueError, match="episode_steps must be >= 0"):
        suite_kwargs(SimpleNamespace(suite_kwargs={}, episode_steps=-1))
    assert suite_kwargs(SimpleNamespace(suite_kwargs={"goal_observable": False}, episode_steps=7)) == \
        {"goal_observable": False, "max_episode_steps": 7}


def _demo(**changes):
    td = TensorDict(observation=torch.randn(10, 6), return_to_go=torch.ones(10, 1), batch_size=[10])
    for k, v in changes.items():
        if v is None:
            del td[k]
        else:
            td[k] = v
    return td


@pytest.mark.parametrize("changes, match", [
    (dict(return_to_go=torch.full((10, 1), float("nan"))), "'return_to_go' holds NaN"),
    (dict(observation=torch.full((10, 6), float("inf"))), "'observation' holds NaN or inf"),
    (dict(observation=None), "no 'observation'"), (dict(return_to_go=None), "no 'return_to_go'")])
def test_demo_refused_before_it_reaches_a_policy(changes, match):
    with pytest.raises(ValueError, match=match):
        demo_without_actions(_demo(**changes))


def test_float64_demo_is_cast():
    demo = demo_without_actions(_demo(observation=torch.randn(10, 6, dtype=torch.float64)))
    assert demo["observation"].dtype == torch.float32 and "action" not in demo.keys()


@pytest.mark.parametrize("names, match", [("s3_3-g1_1", "is a training task"), ("s9_9-g1_1", "unknown task"),
                                          ("s3_2-g1_1,s3_2-g1_1", "repeats")])
def test_adaptation_tasks(names, match):
    with pytest.raises(ValueError, match=match):
        adaptation_tasks(get_suite("pointmaze"), TINY, names)
    assert adaptation_tasks(get_suite("pointmaze"), TINY, "s3_3-g4_4") == ["s3_3-g4_4"]  # a validation task
    assert len(adaptation_tasks(get_suite("pointmaze"), TINY)) == 10


# ------------------------------------------------------------------------- damaged stored data

def _dataset(root):
    """A complete two-task dataset (one training task 'a', one test task 'b') of 3 steps."""
    n, length = 2, 3
    write_json(root / "meta.json", {
        "format_version": 1, "suite": "toy", "suite_kwargs": {}, "episodes": n, "demos": 1, "noise": 0.1,
        "seed": 0, "obs_dim": 4, "act_dim": 2, "episode_length": length, "task_names": None,
        "tasks": [{"task_id": 0, "name": "a", "split": "train"}, {"task_id": 1, "name": "b", "split": "test"}]})

    def part(k):
        done = torch.zeros(k, length, 1, dtype=torch.bool)
        done[:, -1] = True
        return episode_layout(TensorDict({
            "observation": torch.randn(k, length, 4), "action": torch.rand(k, length, 2),
            "next": {"reward": torch.ones(k, length, 1), "done": done, "success": done.clone()}}, [k, length]))

    write_task(root, "episodes", "a", part(n))
    write_task(root, "demos", "a", part(1))
    write_task(root, "demos", "b", part(1))
    write_json(root / "stats.json", compute_stats(ExpertDataset(root)))
    return ExpertDataset(root)


def _truncate(path, size):
    path.chmod(0o644)
    with open(path, "r+b") as f:
        f.truncate(size)


@pytest.mark.parametrize("part, task, file", [("episodes", "a", "observation.memmap"),
                                              ("demos", "b", "next/reward.memmap"), ("demos", "a", "timestep.memmap")])
def test_truncated_file_is_refused_not_extended(tmp_path, part, task, file):
    data = _dataset(tmp_path)
    path = tmp_path / part / task / file
    _truncate(path, 5)
    with pytest.raises(ValueError, match=rf"{part} of task '{task}' .*\({file} has 5 bytes") as err:
        getattr(data, part)(task)
    assert f"rm -r {tmp_path / part / task} && python -m torchrl_hdt.data.collect" in str(err.value)
    assert path.stat().st_size == 5  # the load did not extend it with zeros (as root it used to)
    with pytest.raises(ValueError, match=f"task '{task}'"):
        data.verify(hashes=False)


def test_zeroed_file_fails_the_hash_check(tmp_path):
    data = _dataset(tmp_path)
    path = tmp_path / "episodes" / "a" / "action.memmap"
    size = path.stat().st_size
    path.chmod(0o644)
    path.write_bytes(b"\0" * size)
    assert data.episodes("a")["action"].abs().sum() == 0  # sizes agree: only the hash can tell
    with pytest.raises(ValueError, match=r"episodes of task 'a' \(action.memmap has other bytes than recorded"):
        data.verify(hashes=True)
    data.verify(hashes=False)


def test_missing_file_and_damaged_manifest(tmp_path):
    data = _dataset(tmp_path)
    (tmp_path / "demos" / "b" / "action.memmap").unlink()
    with pytest.raises(ValueError, match="demos of task 'b' .*action.memmap missing"):
        data.demos("b")
    (tmp_path / "demos" / "a" / "manifest.json").write_text("{truncated")
    with pytest.raises(ValueError, match=r"demos/a/manifest.json is damaged \(not valid JSON"):
        data.demos("a")


def test_loaded_data_never_writes_to_disk(tmp_path):
    data = _dataset(tmp_path)
    before = (tmp_path / "episodes" / "a" / "observation.memmap").read_bytes()
    data.episodes("a")["observation"].zero_()
    assert (tmp_path / "episodes" / "a" / "observation.memmap").read_bytes() == before
    assert data.episodes("a")["observation"].abs().sum() > 0


def test_datasets_without_manifests_still_load(tmp_path, caplog):
    data = _dataset(tmp_path)
    expected = data.episodes("a")["observation"].clone()
    for manifest in tmp_path.glob("*/*/manifest.json"):
        manifest.unlink()
    assert torch.equal(data.episodes("a")["observation"], expected)  # shapes from meta.json
    with caplog.at_level("WARNING", logger="torchrl_hdt"):
        data.verify(hashes=True)
    assert len(caplog.records) == 1 and "3 task part(s) were written before manifests" in caplog.text
    _truncate(tmp_path / "episodes" / "a" / "observation.memmap", 8)
    with pytest.raises(ValueError, match="observation.memmap has 8 bytes, 96 expected"):
        data.episodes("a")


@pytest.mark.parametrize("name, text, match", [
    ("meta.json", "{bad", r"meta.json is damaged \(not valid JSON"), ("meta.json", '{"suite": "toy"}', "lacks"),
    ("meta.json", "[]", "not a JSON object"), ("stats.json", "", "stats.json is damaged")])
def test_damaged_json(tmp_path, name, text, match):
    _dataset(tmp_path)
    (tmp_path / name).write_text(text)
    with pytest.raises(ValueError, match=match):
        ExpertDataset(tmp_path).stats


@pytest.mark.parametrize("text, match", [("", "not valid JSON"), ('{"task": "s3_2-g1_1"}', "fields")])
def test_damaged_result_file(tmp_path, text, match):
    demo = TensorDict(observation=torch.randn(5, 4), return_to_go=torch.ones(5, 1), batch_size=[5])
    offline = SimpleNamespace(suite=get_suite("pointmaze"), dataset=SimpleNamespace(demos=lambda name: [demo]))
    path = tmp_path / "s3_2-g1_1" / "seed0" / "result.json"
    path.parent.mkdir(parents=True)
    path.write_text(text)
    with pytest.raises(ValueError, match=rf"result.json is damaged .*{match}.*redo that \(task, seed\) of meta-lfo "
                                         rf"only: rm {path}"):
        run_adaptation(offline, TINY, "meta-lfo", ["s3_2-g1_1"], [0], tmp_path)


# --------------------------------------------------------------------- one process per directory

HOLD = "import sys, time; from torchrl_hdt.lock import lock_directory\nwith lock_directory(sys.argv[1]):\n" \
       "    print('locked', flush=True); time.sleep(600)"


@pytest.fixture
def held(tmp_path):
    """A directory whose lock another process holds (and that process)."""
    proc = subprocess.Popen([sys.executable, "-c", HOLD, str(tmp_path / "d")], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline() == "locked\n"
    yield tmp_path / "d", proc
    proc.kill()
    proc.wait()


def test_second_process_on_a_directory_refuses_at_once(held):
    directory, proc = held
    with pytest.raises(BlockingIOError, match=f"run directory {directory} in use by PID {proc.pid}"):
        with lock_directory(directory, "run directory"):
            pass
    with pytest.raises(BlockingIOError, match=r"use another directory; or share it$"):  # the caller's hint
        with lock_directory(directory, "run directory", hint="; or share it"):
            pass
    with pytest.raises(BlockingIOError, match=f"dataset directory {directory} in use by PID {proc.pid}"):
        collect("pointmaze", directory, episodes=1, progress=False)
    assert sorted(p.name for p in directory.iterdir()) == [".lock"]  # nothing started
    proc.kill()
    proc.wait()
    with lock_directory(directory, "run directory"):  # the dead holder's lock is taken over
        assert (directory / ".lock").read_text() == f"{os.getpid()}\n"
        with lock_directory(directory):  # nested use in one process
            pass


# the child raises KeyboardInterrupt on SIGINT even where pytest runs as a background job (a shell
# without job control starts those with SIGINT ignored, and Python then keeps it ignored)
STAGE = """import signal, sys, time, torch
signal.signal(signal.SIGINT, signal.default_int_handler)
from torchrl_hdt.train.pipeline import run_main
from torchrl_hdt.train.stage import Stage
def step(it):
    print("step", it, flush=True)
    time.sleep(0.05)
    return {}
run_main(lambda: Stage("pretrain", sys.argv[1], 10**6, interval=5, progress=False).run({}, step))
"""


def test_ctrl_c_is_one_line_saying_where_and_that_the_command_resumes(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", STAGE, str(tmp_path)], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)
    while proc.stdout.readline() != "step 7\n":
        pass
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 1 and "Traceback" not in err, err
    assert err.count("\n") == 1 and err.startswith("interrupted: stage pretrain stopped in iteration ")
    assert "checkpointed: 5 iterations" in err and err.endswith("the same command resumes\n")


def _use(directory):
    with lock_directory(directory, "run directory"):
        pass


def test_run_main_makes_os_errors_one_line(tmp_path):
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit, match=r"error: \[Errno 17\] run directory .*file cannot be used \(File exists"):
        run_main(lambda: _use(tmp_path / "file"))
    with pytest.raises(SystemExit, match=r"error: .*Not a directory: .*file/run"):
        run_main(lambda: _use(tmp_path / "file" / "run"))


def test_read_only_run_directory(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=16k", "tmpfs", str(ro)], capture_output=True).returncode:
        pytest.skip("cannot mount a read-only tmpfs here")
    try:
        with pytest.raises(OSError, match=rf"run directory {ro}/run cannot be used \(Read-only file system"):
            _use(ro / "run")
    finally:
        subprocess.run(["umount", str(ro)], check=True)


def test_presets_refuses_bad_sizes(capsys):
    from torchrl_hdt.presets import main

    with pytest.raises(SystemExit):
        main(["--obs-dim", "-1"])
    assert "--obs-dim and --act-dim must be >= 1, got -1 and 4" in capsys.readouterr().err


@pytest.mark.parametrize("change, match", [
    (lambda td: td.exclude("demo"), "reads a demonstration under 'demo'"),
    (lambda td: td.exclude(("demo", "return_to_go")), "'demo' needs 'return_to_go' of shape \\[\\*B, H, D\\], got missing"),
    (lambda td: td.set(("demo", "timestep"), torch.zeros(4, dtype=torch.long)), "needs 'timestep' of shape \\[\\*B, H\\]"),
    (lambda td: td.set(("demo", "return_to_go"), torch.ones(4, 49, 1)), "disagree .*return_to_go \\[4, 49, 1\\]")])
def test_hdt_actor_names_the_bad_demo_entry(change, match):
    from conftest import make_demo, make_window

    from torchrl_hdt.modules import DecisionTransformer, HyperNetwork, make_hdt_actor

    dt = DecisionTransformer(obs_dim=6, act_dim=2, embed_dim=32, n_layers=2)
    actor = make_hdt_actor(dt, HyperNetwork(6, 32, 2, bottleneck=4, embed_dim=16, z_dim=16))
    td = make_window().set("demo", make_demo(h=50))
    actor(td.clone())  # the well-formed input runs
    with pytest.raises(ValueError, match=match):
        actor(change(td))


@pytest.mark.parametrize("change, match", [
    (lambda td: td.exclude("return_to_go"), "the window has no 'return_to_go'"),
    (lambda td: td.exclude("observation"), "the window has no 'observation'"),
    (lambda td: td.exclude("timestep"), "the window has no 'timestep'"),
    (lambda td: td.set("return_to_go", td["return_to_go"][:, 1:]), "'return_to_go' has shape \\[4, 19, 1\\], expected \\[4, 20, 1\\]"),
    (lambda td: td.set("return_to_go", td["return_to_go"][..., 0]), "'return_to_go' has shape \\[4, 20\\], expected \\[4, 20, 1\\]"),
    (lambda td: td.set("timestep", td["timestep"][:, 1:]), "'timestep' has shape \\[4, 19\\]"),
    (lambda td: td.set("mask", td["mask"][:, 1:]), "'mask' has shape \\[4, 19\\]"),
    (lambda td: td.set("action", td["action"][:, 1:]), "'action' has shape \\[4, 19, 2\\]")])
def test_dt_actor_names_the_bad_window_entry(change, match):
    from conftest import make_window

    from torchrl_hdt.modules import DecisionTransformer, make_dt_actor

    actor = make_dt_actor(DecisionTransformer(obs_dim=6, act_dim=2, embed_dim=32, n_layers=1))
    td = make_window()
    actor(td.clone())  # the well-formed input runs
    with pytest.raises(ValueError, match=match):
        actor(change(td))


@pytest.mark.parametrize("argv, match", [
    (["model=nope"], "Could not find 'model/nope'"), (["init=nope"], "init must be hypernet"),
    (["seeds=[-1]"], "seeds must be distinct integers >= 0"), (["seeds=[1,1]"], "seeds must be distinct"),
    (["threads=0"], "threads must be >= 1"), (["workers=0"], "workers must be >= 1"),
    (["episode_steps=-5"], "episode_steps must be >= 0"), (["lfo.lr=fast"], "lfo.lr takes a float")])
def test_example_options_are_refused_before_any_work(argv, match):
    from pathlib import Path

    from torchrl_hdt.train.pipeline import example_config

    with pytest.raises(ValueError, match=match):
        example_config(Path(__file__).parents[1] / "examples" / "configs", "meta_lfo", argv)
