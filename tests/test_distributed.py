"""Data-parallel offline training under torchrun (2 CPU processes, gloo): the same updates as one
process on the union of the ranks' shards, resumable, checkpoints from rank 0 only."""
import io
import json
import os
import re
import shutil
import subprocess
import sys
import textwrap
import zipfile

import pytest
import torch

from torchrl_hdt.data.collect import collect
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.data.sampler import MultiTaskSampler
from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.distributed import all_reduce_gradients, world
from torchrl_hdt.train.offline import fit_offline
from torchrl_hdt.train.provenance import state_digest
from torchrl_hdt.train.stage import Stage

CFG = get_training_preset("tiny").replace(offline=dict(batch_per_task=4, updates_per_iteration=2, warmup_steps=1),
                                          checkpoint_interval=1, autocast=False)
TASKS = ["s3_3-g1_1", "s4_4-g2_2"]

FIT = """
import os, sys, torch
from torchrl_hdt.data.dataset import ExpertDataset
from torchrl_hdt.modules import DecisionTransformer, make_dt_actor
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.distributed import init_distributed, is_main, world
from torchrl_hdt.train.learner import Learner
from torchrl_hdt.train.offline import fit_offline

data, out, iterations = sys.argv[1], sys.argv[2], [int(i) for i in sys.argv[3].split(",")]
torch.set_num_threads(1)
init_distributed(torch.device("cpu"))
crash_at, calls = int(os.environ.get("CRASH_AT_UPDATE", 0)), [0]
if crash_at and is_main():  # rank 0 dies at the start of that update, as if killed
    update = Learner.update
    def crashing(self, batch):
        calls[0] += 1
        if calls[0] == crash_at:
            os._exit(3)
        return update(self, batch)
    Learner.update = crashing
cfg = get_training_preset("tiny").replace(offline=dict(batch_per_task=4, updates_per_iteration=2, warmup_steps=1),
                                          checkpoint_interval=1, autocast=False)
torch.manual_seed(1 + world()[0])  # ranks start apart: rank 0's weights must reach every rank
dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2, dropout=0.0)
for n in iterations:  # a stage extended in a second run resumes from rank 0's checkpoint
    fit_offline("pretrain", make_dt_actor(dt), [dt], ExpertDataset(data), cfg, n, out, progress=False)
if is_main():
    torch.save(dt.state_dict(), out + "/final.pt")
"""


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp-data")
    collect("pointmaze", root, episodes=2, demos=1, tasks=TASKS, suite_kwargs={"max_episode_steps": 25},
            progress=False)
    return root


def single_process(data, directory, iterations: int) -> dict:
    torch.manual_seed(1)
    dt = DecisionTransformer(6, 2, embed_dim=32, n_layers=2, dropout=0.0)  # dropout 0: under torchrun every rank draws its own masks
    fit_offline("pretrain", make_dt_actor(dt), [dt], ExpertDataset(data), CFG, iterations, directory,
                progress=False)
    return dt.state_dict()


def torchrun(tmp_path, data, out, iterations: str, env: dict | None = None):
    script = tmp_path / "fit.py"
    script.write_text(textwrap.dedent(FIT))
    return subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           str(script), str(data), str(out), iterations],
                          capture_output=True, text=True, timeout=300, env=None if env is None else {**os.environ, **env})


def test_two_processes_make_the_single_process_updates(data, tmp_path):
    expected = single_process(data, tmp_path / "single", 3)
    out = tmp_path / "ddp"
    out.mkdir()
    proc = torchrun(tmp_path, data, out, "2,3")  # 2 iterations, then resumed to 3
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = torch.load(out / "final.pt")
    for k, v in expected.items():
        torch.testing.assert_close(got[k], v, rtol=1e-5, atol=1e-6, msg=k)
    ckpt = Stage("pretrain", out, 3).record()
    assert ckpt["iteration"] == 3 and len(ckpt["history"]) == 3
    single = Stage("pretrain", tmp_path / "single", 3).record()
    for a, b in zip(ckpt["history"], single["history"]):  # logged losses: the mean over both ranks
        assert a["loss"] == pytest.approx(b["loss"], rel=1e-5)


def test_resume_after_an_interruption_under_ddp_equals_the_uninterrupted_run(data, tmp_path):
    """Rank 0 dies at the first update of iteration 3 (after the checkpoint of iteration 2): the
    launch fails, the same command then resumes and ends with the weights of one uninterrupted run."""
    expected = single_process(data, tmp_path / "single", 3)
    out = tmp_path / "ddp"
    out.mkdir()
    crashed = torchrun(tmp_path, data, out, "3", env={"CRASH_AT_UPDATE": str(2 * CFG.offline.updates_per_iteration + 1)})
    assert crashed.returncode != 0 and not (out / "final.pt").exists()
    assert Stage("pretrain", out, 2).record()["iteration"] == 2
    proc = torchrun(tmp_path, data, out, "3")
    assert proc.returncode == 0, proc.stderr[-3000:]
    got = torch.load(out / "final.pt")
    for k, v in expected.items():
        torch.testing.assert_close(got[k], v, rtol=1e-5, atol=1e-6, msg=k)


def test_shards_together_are_the_single_process_batch(data):
    whole = MultiTaskSampler(ExpertDataset(data), batch_per_task=4, context=5, seed=3).sample()
    shards = [MultiTaskSampler(ExpertDataset(data), batch_per_task=4, context=5, seed=3, shard=(r, 2)).sample()
              for r in range(2)]
    assert shards[0].shape == (4,)  # 2 of every task's 4 windows
    for task in range(2):  # rows task-major: a rank holds a slice of every task's M
        rows = slice(task * 4, task * 4 + 4)
        glued = torch.cat([s["observation"][task * 2:task * 2 + 2] for s in shards])
        torch.testing.assert_close(glued, whole["observation"][rows])
    with pytest.raises(ValueError, match="multiple of world_size"):
        MultiTaskSampler(ExpertDataset(data), batch_per_task=3, shard=(0, 2))


def test_one_process_reduction_is_the_mean():
    assert world() == (0, 1)
    w = torch.nn.Parameter(torch.ones(3))
    (w * torch.tensor([1.0, 2.0, 3.0])).sum().backward()  # the gradient of a loss summed over 4 steps
    mean = all_reduce_gradients([w], torch.tensor(8.0), torch.tensor(4.0))
    assert mean == 2.0 and w.grad.tolist() == [0.25, 0.5, 0.75]


PIPELINE = """
import json, sys, torch
from torchrl_hdt.train import get_training_preset
from torchrl_hdt.train.distributed import is_main
from torchrl_hdt.train.pipeline import run_offline
from torchrl_hdt.train.runner import run_adaptation

run_dir, data = sys.argv[1], sys.argv[2]
torch.set_num_threads(1)
cfg = get_training_preset("tiny")
off = run_offline("pointmaze", cfg, run_dir, data, workers=1, progress=False, suite_kwargs={"max_episode_steps": 20})
results = run_adaptation(off, cfg, "meta-il", ["s3_2-g1_1", "s3_4-g1_6"], [0, 1], run_dir + "/adapt", progress=False)
if is_main():
    print(json.dumps([[r.task, r.seed, r.before, r.after] for r in results]))
"""


def test_the_whole_pipeline_under_torchrun_matches_one_process(tmp_path):
    """Rank 0 collects, both ranks pre-train and train the hypernetwork data-parallel, the four
    (task, seed) adaptations are shared out; the results are those of one process."""
    script = tmp_path / "pipeline.py"
    script.write_text(textwrap.dedent(PIPELINE))
    data = tmp_path / "data"
    runs = []
    for launch in (["-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2"], []):
        run_dir = tmp_path / f"run{len(runs)}"
        proc = subprocess.run([sys.executable, *launch, str(script), str(run_dir), str(data)],
                              capture_output=True, text=True, timeout=900)
        assert proc.returncode == 0, proc.stderr[-3000:]
        runs.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    assert runs[0] == runs[1] and len(runs[0]) == 4


REPRODUCE = ["--scale", "tiny", "--episode-steps", "20", "--workers", "1", "--methods", "hdt", "--settings", "meta-il",
             "--tasks", "s3_2-g1_1", "s3_4-g1_6", "--seeds", "0", "1", "--train-tasks", "0", "--threads", "1", "--quiet"]
ROOT = "pointmaze-goal-observable-tiny"


def _adapted(path) -> dict:
    """The trained parameters (adapters) in an adaptation stage's checkpoint."""
    with zipfile.ZipFile(path) as z:
        name = next(n for n in z.namelist() if n.endswith("state.trained/state.pt"))
        return torch.load(io.BytesIO(z.read(name)), weights_only=False)


def test_the_reproduction_under_torchrun_shares_the_adaptations_and_keeps_them_apart(tmp_path):
    """``torchrun -m torchrl_hdt.reproduce`` on one run directory (what its lock's refusal
    advises): the offline stages data-parallel, the four (task, seed) adaptations shared out, each
    adapted once, by one rank, and on its own: one process adapting the same offline models gets
    every result and every adapted weight again (all-reducing the adaptation updates across the
    ranks used to mix two tasks' gradients, and to hang once the ranks' update counts differed)."""
    torchrun = tmp_path / "torchrun"
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
                           "-m", "torchrl_hdt.reproduce", "--run-dir", str(torchrun), *REPRODUCE],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    done = [line for line in proc.stderr.splitlines() if re.search(r"meta-il s3_\d-g1_\d seed \d: success", line)]
    assert len(done) == 4, done
    single = tmp_path / "single"
    shutil.copytree(torchrun, single)  # the same offline models, adapted again by one process
    shutil.rmtree(single / ROOT / "adapt")
    shutil.rmtree(single / ROOT / "results-test")
    proc = subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--run-dir", str(single), *REPRODUCE],
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    tables, adapted = [], []
    for run_dir in (torchrun, single):
        stored = json.loads((run_dir / ROOT / "results-test" / "results.json").read_text())
        tables.append({(r["task"], r["seed"]): (r["before"], r["after"], r["before_return"], r["after_return"])
                       for r in stored["results"]["HDT"]["meta-il"]})
        adapted.append({p.name: state_digest({"trained": _adapted(p)})  # bit for bit
                        for p in (run_dir / ROOT / "adapt").rglob("meta_il-*-seed?.pt")})
    assert tables[0] == tables[1] and len(tables[0]) == 4
    assert adapted[0] == adapted[1] and len(adapted[0]) == 4


def test_the_baselines_are_refused_under_torchrun(tmp_path):
    """Their offline stages are not data-parallel: every rank would train and write the same files."""
    env = {**os.environ, "WORLD_SIZE": "2"}
    proc = subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--run-dir", str(tmp_path),
                           *REPRODUCE[:6], "--methods", "iql"], capture_output=True, text=True, timeout=300, env=env)
    assert proc.returncode != 0 and "under torchrun only the DT-based methods run" in proc.stderr, proc.stderr[-2000:]
    assert not any(tmp_path.iterdir())  # refused before anything started
