"""Expert collection: determinism, resumption after a crash, settings checks, report, CLI."""
import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase, StepCounter, TransformedEnv

from torchrl_hdt.data.collect import collect, episode_seeds, main
from torchrl_hdt.data.dataset import EPISODE_KEYS, ExpertDataset
from torchrl_hdt.envs.suite import Suite, Task, get_suite

T = 12
CRASH = "TOY_SUITE_CRASH"  # "task:reset_number:raise|exit|sleep": crash (or hang) a toy env at that reset


class ToyEnv(EnvBase):
    """A point in the plane pushed by the action (plus seeded noise) towards a task-specific goal."""

    def __init__(self, name, goal):
        super().__init__(batch_size=())
        self.observation_spec = Composite(
            observation=Unbounded((2,)), expert_observation=Unbounded((4,)),
            success=Categorical(2, (1,), dtype=torch.bool))
        self.action_spec = Bounded(-1.0, 1.0, (2,))
        self.reward_spec = Unbounded((1,))
        self.goal = torch.tensor(goal)
        self.rng = torch.Generator().manual_seed(0)
        self.crash = None
        name_, _, rest = os.environ.get(CRASH, "").partition(":")
        if name_ == name:
            at, mode = rest.split(":")
            self.crash = (int(at), mode)
        self.resets = 0

    def _obs(self, success):
        return TensorDict(observation=self.pos.clone(), expert_observation=torch.cat([self.pos, self.goal]),
                          success=torch.tensor([success]))

    def _reset(self, td):
        self.resets += 1
        if self.crash and self.resets == self.crash[0]:
            if self.crash[1] == "exit":
                os._exit(3)
            if self.crash[1] == "sleep":
                time.sleep(600)
            raise RuntimeError("simulated crash")
        self.pos = torch.rand(2, generator=self.rng) * 2 - 1
        return self._obs(False)

    def _step(self, td):
        self.pos = self.pos + 0.3 * td["action"] + 0.05 * torch.randn(2, generator=self.rng)
        dist = (self.pos - self.goal).norm()
        out = self._obs(bool(dist < 0.3))
        out.set("reward", (1.0 - dist).reshape(1))
        out.set("done", torch.zeros(1, dtype=torch.bool))
        out.set("terminated", torch.zeros(1, dtype=torch.bool))
        return out

    def _set_seed(self, seed):
        self.rng.manual_seed(seed)


class ToyExpert:
    def __call__(self, td):
        obs = td["expert_observation"]
        return td.set("action", (3.0 * (obs[..., 2:] - obs[..., :2])).clamp(-1, 1))


class ToySuite(Suite):
    name = "toy"
    obs_dim, act_dim, max_episode_steps = 2, 2, T

    def __init__(self):
        goals = [(0.5, 0.5), (-0.5, 0.5), (0.5, -0.5), (9.0, 9.0)]
        self._tasks = [Task(i, f"goal{i}", "train" if i < 3 else "test", {"goal": g})
                       for i, g in enumerate(goals)]

    @property
    def tasks(self):
        return self._tasks

    def make_env(self, task, seed=None, **kwargs):
        task = self.task(task)
        env = TransformedEnv(ToyEnv(task.name, task.params["goal"]), StepCounter(max_steps=T))
        if seed is not None:
            env.set_seed(seed)
        return env

    def make_expert(self, task):
        self.task(task)
        return ToyExpert()

    def episode_success(self, reward, success):
        return success.squeeze(-1).sum(-1) > 2


def assert_same_dataset(a, b):
    da, db = ExpertDataset(a), ExpertDataset(b)
    assert da.meta == db.meta and da.is_complete() and db.is_complete()
    for task in da.tasks():
        parts = ("episodes", "demos") if task.split == "train" else ("demos",)
        for part in parts:
            ta, tb = getattr(da, part)(task), getattr(db, part)(task)
            for key in EPISODE_KEYS:
                assert torch.equal(ta[key], tb[key]), (task.name, part, key)
    assert (a / "stats.json").read_text() == (b / "stats.json").read_text()


def run(out, **kwargs):
    args = dict(episodes=3, demos=2, noise=0.2, seed=1, progress=False)
    args.update(kwargs)
    return collect(ToySuite(), out, **args)


def test_collects_layout_noise_and_demos(tmp_path):
    summary = run(tmp_path / "d")
    assert summary["steps"] == (3 * (3 + 2) + 2) * T and summary["tasks"] == ["goal0", "goal1", "goal2", "goal3"]
    data = ExpertDataset(tmp_path / "d")
    assert data.is_complete() and data.meta["episode_length"] == T and data.meta["obs_dim"] == 2
    episodes, demos = data.episodes("goal0"), data.demos("goal0")
    assert episodes.batch_size == (3, T) and demos.batch_size == (2, T)
    assert data.demos("goal3").batch_size == (2, T)
    assert not (tmp_path / "d" / "episodes" / "goal3").exists()  # test task: demos only
    assert "expert_observation" not in episodes.keys()
    # demos are the noise-free expert, episodes are not (but stay in [-1, 1])
    expert = lambda td: (3.0 * (torch.tensor([0.5, 0.5]) - td["observation"])).clamp(-1, 1)
    torch.testing.assert_close(demos["action"], expert(demos))
    assert (episodes["action"] - expert(episodes)).abs().mean() > 0.05
    assert episodes["action"].abs().max() <= 1.0
    # the episodes differ from one another (seeded per episode)
    assert not torch.equal(episodes["observation"][0], episodes["observation"][1])


def test_rerun_is_noop_and_settings_are_checked(tmp_path, capsys):
    run(tmp_path, progress=True)
    assert "collect toy" in capsys.readouterr().err  # the progress bar
    before = (tmp_path / "stats.json").read_text()
    assert run(tmp_path, progress=True)["steps"] == 0
    assert "collect" not in capsys.readouterr().err  # nothing to collect: no empty bar
    assert (tmp_path / "stats.json").read_text() == before
    with pytest.raises(ValueError, match="other settings.*noise"):
        run(tmp_path, noise=0.3)
    with pytest.raises(ValueError, match="other settings"):
        run(tmp_path, tasks=["goal0"])
    summary = run(tmp_path, noise=0.3, overwrite=True)
    assert summary["steps"] > 0 and ExpertDataset(tmp_path).meta["noise"] == 0.3
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("not a dataset")
    with pytest.raises(ValueError, match="not a dataset"):
        run(tmp_path / "other")


def test_resume_after_crash_equals_uninterrupted(tmp_path, monkeypatch):
    run(tmp_path / "clean")
    # goal1's env dies at its 3rd reset: its episodes part is half collected
    monkeypatch.setenv(CRASH, "goal1:3:raise")
    with pytest.raises(RuntimeError, match="simulated crash"):
        run(tmp_path / "crashed")
    data = ExpertDataset(tmp_path / "crashed")
    assert data.is_complete("goal0") and not data.is_complete("goal1")
    assert not (tmp_path / "crashed" / "episodes" / "goal1").exists()
    assert not data.is_complete() and not (tmp_path / "crashed" / "stats.json").exists()
    monkeypatch.delenv(CRASH)
    summary = run(tmp_path / "crashed")
    assert summary["tasks"] == ["goal1", "goal2", "goal3"]
    assert_same_dataset(tmp_path / "clean", tmp_path / "crashed")


def test_killed_worker_process_then_resume(tmp_path, monkeypatch):
    """Two spawned workers, one killed hard mid-task; resumed in-process, equal to a clean run."""
    run(tmp_path / "clean")
    monkeypatch.setenv(CRASH, "goal2:2:exit")
    with pytest.raises(Exception) as err:
        run(tmp_path / "crashed", workers=2)
    assert "terminated abruptly" in str(err.value) or "BrokenProcessPool" in type(err.value).__name__
    data = ExpertDataset(tmp_path / "crashed")
    assert not data.is_complete("goal2")
    assert not (tmp_path / "crashed" / "episodes" / "goal2").exists()
    assert list((tmp_path / "crashed" / "episodes").glob(".goal2.tmp-*")) == []  # crashed before writing
    monkeypatch.delenv(CRASH)
    run(tmp_path / "crashed")
    assert_same_dataset(tmp_path / "clean", tmp_path / "crashed")


def test_stale_temporaries_are_removed_on_resume(tmp_path):
    run(tmp_path, tasks=["goal0"])
    stale = tmp_path / "demos" / ".goal0.tmp-dead"
    stale.mkdir()
    assert run(tmp_path, tasks=["goal0"])["steps"] == 0
    assert not stale.exists()


def test_seeds_are_distinct_per_coordinate():
    seeds = {episode_seeds(0, t, p, i) for t in range(5) for p in ("episodes", "demos") for i in range(50)}
    assert len(seeds) == 500
    assert episode_seeds(1, 0, "episodes", 0) != episode_seeds(0, 0, "episodes", 0)


def test_report(tmp_path, caplog):
    with caplog.at_level("WARNING", logger="torchrl_hdt"):
        run(tmp_path, report=True)
    report = json.loads((tmp_path / "report.json").read_text())
    rows = {r["task"]: r for r in report["tasks"]}
    data = ExpertDataset(tmp_path)
    demos = data.demos("goal0")
    expected = (demos["next", "success"].squeeze(-1).sum(-1) > 2).float().mean().item()
    assert rows["goal0"]["demos_success"] == pytest.approx(expected)
    assert rows["goal0"]["episodes_return"] == pytest.approx(
        data.episodes("goal0")["next", "reward"].sum((1, 2)).mean().item(), rel=1e-5)
    assert "episodes_success" not in rows["goal3"] and "demos_success" in rows["goal3"]
    assert rows["goal3"]["demos_success"] == 0.0  # its goal is out of reach in T steps
    md = (tmp_path / "report.md").read_text()
    assert "| 3 | goal3 | test |" in md and "train/episodes_success" in md
    # the failing demo (goal3's; goals 0-2 succeed) is named in all three places, and only it
    assert [t for t, r in rows.items() if r["demos_success"] < 1.0] == report["failing_demos"] == ["goal3"]
    assert "fails the success criterion: goal3." in md
    assert any("goal3" in r.getMessage() and r.levelname == "WARNING" for r in caplog.records)


def test_unknown_suite_and_task(tmp_path):
    try:
        import torchrl_hdt.envs.metaworld  # noqa: F401  (get_suite imports every built-in suite)
        import torchrl_hdt.envs.pointmaze  # noqa: F401
    except ImportError as e:
        pytest.skip(f"built-in suites not importable yet: {e}")
    with pytest.raises(ValueError, match="unknown suite"):
        get_suite("no-such-suite")
    with pytest.raises(ValueError, match="unknown suite"):
        collect("no-such-suite", tmp_path, episodes=1)
    with pytest.raises(ValueError, match="unknown task 'nope'"):
        run(tmp_path, tasks=["nope"])


def test_pointmaze_cli_integration(tmp_path):
    """The real PointMaze suite through the command line: 2 tasks, 2 episodes, 40 steps."""
    try:
        import torchrl_hdt.envs.metaworld  # noqa: F401  (get_suite imports every built-in suite)
        from torchrl_hdt.envs.pointmaze import PointMazeSuite
    except ImportError as e:
        pytest.skip(f"torchrl_hdt.envs.pointmaze (or metaworld) not importable yet: {e}")
    train, test = PointMazeSuite().tasks_in("train")[0].name, PointMazeSuite().tasks_in("test")[0].name
    argv = ["--suite", "pointmaze", "--episodes", "2", "--demos", "1", "--noise", "0.1",
            "--out", str(tmp_path), "--tasks", train, test, "--max-episode-steps", "40", "--report"]
    summary = main(argv)
    assert summary["steps"] == (2 + 1 + 1) * 40
    data = ExpertDataset(tmp_path)
    assert data.is_complete() and data.meta["suite_kwargs"] == {"max_episode_steps": 40}
    episodes = data.episodes(train)
    assert episodes.batch_size == (2, 40) and episodes["observation"].shape[-1] == data.meta["obs_dim"] == 6
    assert episodes["action"].shape[-1] == 2 and episodes["next", "done"][:, -1].all()
    assert data.demos(test).batch_size == (1, 40)
    assert data.stats["obs_loc"].shape == (6,) and data.stats["tasks"] == [train]
    assert (tmp_path / "report.md").exists()
    assert main(argv)["steps"] == 0  # resumed: nothing left to do


def test_multisync_collector_workers_give_the_single_process_dataset(tmp_path):
    """PointMaze through TorchRL's MultiSyncCollector (the CLI's --collector-workers): 3 noisy
    episodes split 2 + 1 over two worker processes, bit-identical to one process."""
    pytest.importorskip("torchrl_hdt.envs.pointmaze")
    args = ["--suite", "pointmaze", "--episodes", "3", "--demos", "1", "--tasks", "s3_3-g1_1,s3_2-g1_1",
            "--max-episode-steps", "20"]
    main([*args, "--out", str(tmp_path / "one")])
    assert main([*args, "--out", str(tmp_path / "multi"), "--collector-workers", "2"])["steps"] == (3 + 1 + 1) * 20
    assert_same_dataset(tmp_path / "one", tmp_path / "multi")
    with pytest.raises(ValueError, match="collector_workers"):
        collect("pointmaze", tmp_path / "x", episodes=1, workers=2, collector_workers=2)
    with pytest.raises(ValueError, match="vectorized"):
        run(tmp_path / "toy", collector_workers=2)  # the toy suite steps its envs one by one


def test_base_seed_reaches_the_env(tmp_path):
    """Noise-free demos differ between base seeds only if every episode reseeds the env."""
    run(tmp_path / "s1", tasks=["goal0"])
    run(tmp_path / "s2", tasks=["goal0"], seed=2)
    first = [ExpertDataset(tmp_path / s).demos("goal0")["observation"][:, 0] for s in ("s1", "s2")]
    assert not torch.equal(*first)
    assert not torch.equal(first[0][0], first[0][1])  # and each demo has its own seed


def test_full_disk_stops_cleanly_and_resumes(tmp_path, monkeypatch):
    real = shutil.disk_usage
    checks = []

    def disk_usage(path):  # room for two task parts, then none
        checks.append(path)
        return real(path)._replace(free=real(path).free if len(checks) <= 2 else 1000)

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)
    with pytest.raises(OSError, match=r"disk full .*the 5 still missing need 0.0 MB") as err:
        run(tmp_path / "full")
    assert err.value.errno == errno.ENOSPC
    assert sorted(p.name for p in (tmp_path / "full").glob("*/*")) == ["goal0", "goal0"]  # kept
    assert not list((tmp_path / "full").glob("*/.*"))  # no partial part left
    monkeypatch.undo()
    run(tmp_path / "full")
    run(tmp_path / "ref")
    assert_same_dataset(tmp_path / "full", tmp_path / "ref")


@pytest.fixture
def small_disk(tmp_path):
    """A 96 KiB tmpfs (root only; skipped where mounting is not allowed)."""
    mount = tmp_path / "disk"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(mount)],
                      capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    yield mount
    subprocess.run(["umount", str(mount)], check=True)


def test_real_full_disk(small_disk):
    with pytest.raises(OSError, match="disk full while collecting") as err:  # each file takes a 4 KiB page
        run(small_disk / "data")
    assert err.value.errno == errno.ENOSPC
    assert not list((small_disk / "data").glob("*/.*"))  # the partial part is removed: the space is free
    written = ExpertDataset(small_disk / "data")
    assert written.tasks("train")[0].name == "goal0" and written.is_complete("goal0")
    written.verify(hashes=True)


def _children(pid):
    """The PIDs whose parent is ``pid`` (from /proc)."""
    children = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            children.append(int(stat.parent.name))
    return children


def _alive(pid):
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers die with their parent on Linux")
def test_workers_die_with_their_parent(tmp_path):
    script = ("import sys; sys.path.insert(0, sys.argv[1]); from test_collect import run; "
              "run(__import__('pathlib').Path(sys.argv[2]), workers=2)")
    env = dict(os.environ, **{CRASH: "goal0:1:sleep"})  # one worker hangs: the collection never ends
    parent = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).parent), str(tmp_path / "d")],
                              env=env)
    deadline = time.monotonic() + 120
    while len(workers := _children(parent.pid)) < 2:
        assert parent.poll() is None and time.monotonic() < deadline, "no workers started"
        time.sleep(0.1)
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    deadline = time.monotonic() + 5
    while any(map(_alive, workers)) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not any(map(_alive, workers)), f"orphans survive: {[w for w in workers if _alive(w)]}"


def test_episode_starts_any_moves_the_episodes_not_the_demos(tmp_path):
    """PointMaze episodes from any cell (``episode_starts="any"``): recorded in meta.json, the demos
    keep the task's start; a suite without other starts refuses the option."""
    pytest.importorskip("torchrl_hdt.envs.pointmaze")
    args = dict(episodes=6, demos=1, tasks=["s3_3-g1_1"], suite_kwargs={"max_episode_steps": 5}, progress=False)
    collect("pointmaze", tmp_path / "task", **args)
    collect("pointmaze", tmp_path / "any", episode_starts="any", report=True, **args)
    task, any_ = ExpertDataset(tmp_path / "task"), ExpertDataset(tmp_path / "any")
    assert "episode_starts" not in task.meta and any_.meta["episode_starts"] == "any"
    assert "from any free cell" in (tmp_path / "any" / "report.md").read_text()
    near = lambda xy: ((xy - torch.tensor([-0.5, 0.5])).abs() <= 0.25 + 1e-5).all(-1)  # cell (3, 3)
    assert near(task.episodes("s3_3-g1_1")["observation"][:, 0, :2]).all()
    assert near(any_.episodes("s3_3-g1_1")["observation"][:, 0, :2]).sum() <= 1
    torch.testing.assert_close(any_.demos("s3_3-g1_1")["observation"], task.demos("s3_3-g1_1")["observation"])
    with pytest.raises(ValueError, match="other settings.*episode_starts"):
        collect("pointmaze", tmp_path / "task", episode_starts="any", **args)
    with pytest.raises(ValueError, match="episode_starts must be one of"):
        run(tmp_path / "toy", episode_starts="any")
