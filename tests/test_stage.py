import random
from pathlib import Path

import numpy as np
import pytest
import torch
from torchrl.checkpoint import Checkpoint, StateDictCheckpointAdapter

from torchrl_hdt.train.stage import GeneratorState, Stage


class Boom(RuntimeError):
    pass


def make(seed=0):
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(3, 8), torch.nn.Dropout(0.5), torch.nn.Linear(8, 1))
    opt = torch.optim.Adam(net.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(seed)
    return net, opt, gen


def run(directory, iterations=7, fail_at=None, interval=2, made_from=None, logger=None):
    net, opt, gen = make()
    calls = []

    def step(it):
        if it == fail_at:
            raise Boom()
        x = torch.randn(16, 3, generator=gen)
        loss = net(x).pow(2).mean()  # dropout uses the global RNG
        opt.zero_grad()
        loss.backward()
        opt.step()
        calls.append(it)
        return {"loss": loss.item(), "extra": [it]}

    stage = Stage("fit", directory, iterations, interval, progress=False, made_from=made_from, logger=logger)
    out = stage.run({"net": net, "opt": opt, "gen": GeneratorState(gen)}, step)
    return net, out, calls


@pytest.mark.parametrize("fail_at", [0, 1, 3, 6])
def test_resume_equals_uninterrupted(tmp_path, fail_at):
    ref, ref_out, _ = run(tmp_path / "a")
    with pytest.raises(Boom):
        run(tmp_path / "b", fail_at=fail_at)
    net, out, calls = run(tmp_path / "b")
    assert calls[0] == (fail_at // 2) * 2  # lost at most the current interval
    for p, q in zip(ref.parameters(), net.parameters()):
        assert torch.equal(p, q)
    assert [h["loss"] for h in out["history"]] == [h["loss"] for h in ref_out["history"]]


@pytest.mark.parametrize("same_logger", [True, False])
def test_a_resumed_stage_logs_every_step_once(tmp_path, same_logger):
    """Step 4 ran after the checkpoint at 4 and before the crash in step 5; resumed (with the
    CSV file still open in the same logger, or by a new one) the log is the uninterrupted run's."""
    from torchrl_hdt.record.loggers import make_logger

    csv = lambda root: (root / "logs" / "scalars" / "fit" / "loss.csv").read_text()  # noqa: E731
    run(tmp_path / "a", logger=make_logger("csv", tmp_path / "a"))
    steps = [row.split(",")[0] for row in csv(tmp_path / "a").split()]
    assert steps == [str(i) for i in range(7)]
    logger = make_logger("csv", tmp_path / "b")
    with pytest.raises(Boom):
        run(tmp_path / "b", fail_at=5, logger=logger)
    assert [row.split(",")[0] for row in csv(tmp_path / "b").split()] == ["0", "1", "2", "3"]  # the checkpoint's
    run(tmp_path / "b", logger=logger if same_logger else make_logger("csv", tmp_path / "b"))
    assert csv(tmp_path / "b") == csv(tmp_path / "a")


def test_finished_stage_is_a_noop_and_loads_the_final_state(tmp_path):
    ref, _, _ = run(tmp_path)
    net, out, calls = run(tmp_path)
    assert calls == [] and out["resumed_from"] == 7
    for p, q in zip(ref.parameters(), net.parameters()):
        assert torch.equal(p, q)
    assert Stage("fit", tmp_path, 7).done


def test_more_iterations_extend_a_finished_stage_and_fewer_are_refused(tmp_path):
    run(tmp_path)
    _, out, calls = run(tmp_path, iterations=9)  # e.g. --set pretrain_iterations=... raised
    assert calls == [7, 8] and out["iteration"] == 9 and len(out["history"]) == 9
    with pytest.raises(ValueError, match="9 iterations of fit, more than the 5 asked for"):
        run(tmp_path, iterations=5)


def test_bad_arguments(tmp_path):
    with pytest.raises(ValueError):
        Stage("x", tmp_path, iterations=3, interval=0)


@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04 garbage", "truncate"])
def test_damaged_checkpoint_falls_back_to_the_previous_one(tmp_path, damage, caplog):
    ref, _, _ = run(tmp_path / "ref")
    with pytest.raises(Boom):
        run(tmp_path / "b", fail_at=5)  # checkpoints at 2 and 4: fit.pt holds 4, fit.prev.pt 2
    path = tmp_path / "b" / "fit.pt"
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2] if damage == "truncate" else damage)
    with caplog.at_level("WARNING", logger="torchrl_hdt"):
        net, out, calls = run(tmp_path / "b")
    assert calls[0] == 2 and "fit.pt" in caplog.text and "previous checkpoint" in caplog.text
    for p, q in zip(ref.parameters(), net.parameters()):
        assert torch.equal(p, q)  # resumed from iteration 2: the same final state


def test_both_checkpoints_damaged_is_one_clear_error(tmp_path):
    with pytest.raises(Boom):
        run(tmp_path, fail_at=5)
    for name in ("fit.pt", "fit.prev.pt"):
        (tmp_path / name).write_bytes(b"garbage")
    with pytest.raises(ValueError, match=r"checkpoint .*fit.pt of stage 'fit' is damaged .*restart this stage "
                                         r"only by deleting it: rm -f .*fit.pt .*fit.prev.pt"):
        run(tmp_path)
    with pytest.raises(ValueError, match="of stage 'fit' is damaged"):
        Stage("fit", tmp_path, 7).done


class Pickled:
    def state_dict(self):
        return {"x": Boom()}

    def load_state_dict(self, state):
        pass


def test_a_checkpoint_that_is_not_a_stage_checkpoint(tmp_path):
    torch.save({"weights": torch.zeros(2)}, tmp_path / "fit.pt")  # a torch.save file is no Checkpoint
    with pytest.raises(ValueError, match="fit.pt: CheckpointError"):
        run(tmp_path)
    Checkpoint(format="archive", weights=torch.nn.Linear(1, 1)).save(tmp_path / "fit.pt")
    with pytest.raises(ValueError, match="not a stage checkpoint"):
        run(tmp_path)
    (tmp_path / "fit.pt").unlink()
    run(tmp_path / "pickled")
    ckpt = Checkpoint(format="archive")
    names = Checkpoint.manifest(tmp_path / "pickled" / "fit.pt")["components"]
    for name in names:  # the same components, one of them pickled code: refused by weights_only
        ckpt.register(name, Pickled(), adapter=StateDictCheckpointAdapter(payload_format="torch"))
    ckpt.save(tmp_path / "fit.pt")
    with pytest.raises(ValueError, match="fit.pt: CheckpointError: Failed to load .*Weights only load failed"):
        run(tmp_path)


def test_stale_temporaries_are_removed(tmp_path, monkeypatch):
    def full(obj, f):
        with open(f, "wb") as fh:
            fh.write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match="No space"):
        run(tmp_path)
    assert list(tmp_path.iterdir()) == []  # the failed save removed its temporary
    monkeypatch.undo()
    (tmp_path / ".fit.pt.tmp-123").write_bytes(b"left by a killed process")
    (tmp_path / "..fit.pt.tmp-123.stage-4").mkdir()  # TorchRL's Checkpoint stages inside it
    run(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.prev.pt", "fit.pt"]


def test_ctrl_c_says_which_stage_stopped_where(tmp_path):
    net, opt, gen = make()

    def step(it):
        if it == 4:
            raise KeyboardInterrupt
        return {"loss": 0.0}

    with pytest.raises(KeyboardInterrupt, match=r"stage fit stopped in iteration 5 of 7 \(checkpointed: 4 iterations"):
        Stage("fit", tmp_path, 7, interval=2, progress=False).run({"net": net}, step)


def draws(directory, iterations=6, fail_at=None):
    """A stage whose every step draws from the global Python, NumPy and torch RNGs."""
    random.seed(0), np.random.seed(0), torch.manual_seed(0)

    def step(it):
        if it == fail_at:
            raise Boom()
        return {"python": random.random(), "numpy": float(np.random.rand()), "torch": torch.rand(()).item()}

    return Stage("draw", directory, iterations, interval=2, progress=False).run({}, step)["history"]


@pytest.mark.parametrize("fail_at", [1, 3, 4])
def test_resume_restores_the_python_numpy_and_torch_rngs(tmp_path, fail_at):
    ref = draws(tmp_path / "a")
    with pytest.raises(Boom):
        draws(tmp_path / "b", fail_at=fail_at)
    random.seed(1), np.random.seed(1), torch.manual_seed(1)  # whatever ran in between
    assert draws(tmp_path / "b") == ref
    assert len({h["numpy"] for h in ref}) == len(ref)


def test_the_checkpoint_is_torchrls_and_record_reads_it_without_the_state(tmp_path):
    run(tmp_path)
    manifest = Checkpoint.manifest(tmp_path / "fit.pt")
    assert manifest["format"] == "torchrl.checkpoint" and manifest["container"] == "archive"
    assert set(manifest["components"]) == {"stage", "rng", "state.net", "state.opt", "state.gen"}
    state = torch.get_rng_state()
    record = Stage("fit", tmp_path, 7).record()
    assert record["iteration"] == 7 and record["done"] and len(record["history"]) == 7
    assert torch.equal(torch.get_rng_state(), state)  # reading the record leaves the RNGs alone
    assert Stage("none", tmp_path, 7).record() is None


def test_a_non_writer_reads_but_never_writes(tmp_path):
    net, opt, gen = make()
    Stage("fit", tmp_path, 3, writer=False, progress=False).run({"net": net}, lambda it: {})
    assert list(tmp_path.iterdir()) == []
    run(tmp_path, iterations=4)
    (tmp_path / ".fit.pt.tmp-1").write_bytes(b"rank 0's save in progress")
    out = Stage("fit", tmp_path, 4, writer=False, progress=False).run({"net": net, "opt": opt,
                                                                       "gen": GeneratorState(gen)}, lambda it: {})
    assert out["resumed_from"] == 4 and (tmp_path / ".fit.pt.tmp-1").exists()


def test_a_checkpoint_without_part_of_the_state_is_refused_by_name(tmp_path):
    run(tmp_path)
    net, opt, gen = make()
    with pytest.raises(ValueError, match=r"of stage 'fit' is damaged \(it lacks \['extra'\]\)"):
        Stage("fit", tmp_path, 7, progress=False).run({"net": net, "extra": torch.nn.Linear(1, 1)}, lambda it: {})


def test_the_record_keeps_the_training_time_summed_over_resumes(tmp_path, monkeypatch):
    clock = iter(range(0, 10_000, 10))  # every perf_counter call 10 s after the one before
    monkeypatch.setattr("torchrl_hdt.train.stage.time.perf_counter", lambda: float(next(clock)))
    with pytest.raises(Boom):
        run(tmp_path, fail_at=5)
    first = Stage("fit", tmp_path, 7).record()["seconds"]  # iterations 0-3 checkpointed
    _, out, calls = run(tmp_path)
    assert calls == [4, 5, 6] and first > 0 and out["seconds"] > first
    assert Stage("fit", tmp_path, 7).record()["seconds"] == out["seconds"]
    assert run(tmp_path)[1]["seconds"] == out["seconds"]  # a finished stage reports what it cost


def test_a_checkpoint_from_before_the_time_was_kept_reports_none(tmp_path, monkeypatch):
    from torchrl_hdt.train import stage as module
    old = module._Record.state_dict
    monkeypatch.setattr(module._Record, "state_dict", lambda self: {k: v for k, v in old(self).items() if k != "seconds"})
    with pytest.raises(Boom):
        run(tmp_path, fail_at=5)
    monkeypatch.setattr(module._Record, "state_dict", old)
    _, out, _ = run(tmp_path)  # resumed: part of the work has no recorded time
    assert out["seconds"] is None and Stage("fit", tmp_path, 7).record()["seconds"] is None


def test_a_checkpoint_made_from_other_values_is_refused_not_resumed_or_read_back(tmp_path):
    with pytest.raises(Boom):
        run(tmp_path / "part", fail_at=3, made_from={"pretrain_iterations": 4})
    with pytest.raises(ValueError, match=r"made from \{'pretrain_iterations': 4\}.*rm -f"):
        run(tmp_path / "part", made_from={"pretrain_iterations": 8})  # would resume a mix
    _, out, calls = run(tmp_path / "part", made_from={"pretrain_iterations": 4})
    assert calls == [2, 3, 4, 5, 6] and out["iteration"] == 7
    assert Stage("fit", tmp_path / "part", 7).record()["made_from"] == {"pretrain_iterations": 4}
    with pytest.raises(ValueError, match="made from"):  # finished: would be read back
        run(tmp_path / "part", made_from={"pretrain_iterations": 8})
    assert run(tmp_path / "part")[2] == []  # a caller that states nothing is not checked
    _, out, calls = run(tmp_path / "part", iterations=9)  # ... and extending, keeps the record
    assert calls == [7, 8] and Stage("fit", tmp_path / "part", 9).record()["made_from"] == {"pretrain_iterations": 4}
    run(tmp_path / "old")  # a checkpoint that records nothing (as before the record kept it)
    _, out, calls = run(tmp_path / "old", iterations=9, made_from={"pretrain_iterations": 8})
    assert calls == [7, 8] and Stage("fit", tmp_path / "old", 9).record()["made_from"] == {"pretrain_iterations": 8}


def test_a_stale_checkpoint_is_set_aside_whole_and_the_stage_trains_anew(tmp_path, caplog):
    d = tmp_path / "fit"
    run(d, made_from={"pretrain_iterations": 4})
    (d / "logs").mkdir()
    (d / "logs" / "loss.csv").write_text("0,1.0\n")
    kept = {p.relative_to(d): p.read_bytes() for p in d.rglob("*") if p.is_file()}
    assert {Path("fit.pt"), Path("fit.prev.pt"), Path("logs/loss.csv")} <= set(kept)

    def stage(made_from, writer=True):
        return Stage("fit", d, 7, progress=False, made_from=made_from, writer=writer)

    assert stage({"pretrain_iterations": 4}).set_aside_if_stale(also=[d / "logs"]) is None  # not stale
    assert stage(None).set_aside_if_stale() is None  # a caller stating nothing is not checked
    assert stage({"pretrain_iterations": 8}, writer=False).set_aside_if_stale() is None  # reads, never moves
    assert {p.relative_to(d) for p in d.rglob("*") if p.is_file()} == set(kept)
    with caplog.at_level("WARNING", logger="torchrl_hdt"):
        aside = stage({"pretrain_iterations": 8}).set_aside_if_stale(also=[d / "logs", d / "absent"])
    assert aside == d / "made-from-pretrain-4" and "moved to" in caplog.text
    assert {p: (aside / p).read_bytes() for p in kept} == kept  # byte for byte, logs included
    assert stage({"pretrain_iterations": 8}).record() is None
    _, out, calls = run(d, made_from={"pretrain_iterations": 8})  # trains anew, from 0
    assert calls == list(range(7)) and Stage("fit", d, 7).record()["made_from"] == {"pretrain_iterations": 8}
    assert run(d / "made-from-pretrain-4", made_from={"pretrain_iterations": 4})[2] == []  # reads back, done
    second = stage({"pretrain_iterations": 4}).set_aside_if_stale()
    assert second == d / "made-from-pretrain-8" and aside.is_dir()
    run(d, made_from={"pretrain_iterations": 8})
    assert stage({"pretrain_iterations": 16}).set_aside_if_stale() == d / "made-from-pretrain-8.1"  # a new name


def test_a_resume_under_another_thread_count_is_recorded_as_a_second_stretch_and_warned(tmp_path, caplog):
    threads = torch.get_num_threads()
    with pytest.raises(Boom):
        run(tmp_path, fail_at=5)  # checkpointed at iteration 4
    other = 2 if threads == 1 else 1
    torch.set_num_threads(other)
    try:
        with caplog.at_level("WARNING", logger="torchrl_hdt"):
            _, out, _ = run(tmp_path)
    finally:
        torch.set_num_threads(threads)
    assert [(r["iterations"], r["threads"]) for r in out["runs"]] == [([0, 4], threads), ([4, 7], other)]
    assert Stage("fit", tmp_path, 7).record()["runs"] == out["runs"]
    assert f"threads {other}, where the checkpoint trained with threads {threads}" in caplog.text
    _, again, _ = run(tmp_path)  # finished: read back, nothing added
    assert again["runs"] == out["runs"] and again["digest"] == out["digest"]
