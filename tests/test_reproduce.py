"""The reproduction command end to end at the tiny scale: every method, both settings, every rule."""
import json
import shutil
import subprocess
import sys

import pytest
from conftest import run_reproduce

from torchrl_hdt.reproduce import summary_rows
from torchrl_hdt.train.comparison import SETTINGS, measured_seconds
from torchrl_hdt.train.methods import METHODS
from torchrl_hdt.train.provenance import models_digest
from torchrl_hdt.train.selection import LFO_RULES
from torchrl_hdt.train.tables import ROW_KEYS

ARGS = ["--scale", "tiny", "--episode-steps", "20", "--workers", "1", "--tasks", "s3_2-g1_1", "--seeds", "0", "1",
        "--train-tasks", "2", "--rules", *LFO_RULES, "--il-curve", "1", "--quiet"]


def reproduce(run_dir, *extra):
    return run_reproduce(run_dir, [*ARGS, *extra])


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    run_dir = tmp_path_factory.mktemp("reproduce")
    return run_dir, reproduce(run_dir)


def test_every_method_and_rule_gets_a_row(run):
    run_dir, proc = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test"
    result = json.loads((out / "results.json").read_text())
    rows = result["rows"]
    assert len(rows) == len(METHODS) * len(LFO_RULES)
    assert {(r["method"], r["rule"]) for r in rows} == {(m.label, r) for m in METHODS.values() for r in LFO_RULES}
    for r in rows:
        assert set(ROW_KEYS) <= set(r) and r["seeds"] == [0, 1] and r["split"] == "test"
        for k in ("train", "no_ft", "meta_il", "meta_lfo"):
            assert 0.0 <= r[k] <= 1.0
    params = {r["method"]: r["finetuned"] for r in rows}
    assert params["HDT"] == params["HDT-Rand"] > params["HDT-IA3"] and params["DT (full fine-tuning)"] > params["HDT"]
    assert result["meta"]["splits"]["validation"] and result["meta"]["machine"]
    assert set(result["meta"]["tasks"]) == {"s3_2-g1_1"}
    offline = result["meta"]["offline_seconds"]  # what each method's offline stages recorded
    assert set(offline) == {m.label for m in METHODS.values()}
    assert all(v > 0 for stages in offline.values() for v in stages.values())
    pretrain = {label: next(k for k in stages if k.startswith("pretrain-")) for label, stages in offline.items()}
    assert pretrain["HDT"] == pretrain["HDT-Rand"] == pretrain["DT (full fine-tuning)"]  # one shared DT
    models = result["meta"]["models"]  # each stage's digest and where it trained, by the same keys
    assert {label: set(stages) for label, stages in models.items()} == {k: set(v) for k, v in offline.items()}
    shared = {label: models[label][pretrain[label]]["digest"] for label in ("HDT", "HDT-Rand", "DT (full fine-tuning)")}
    assert len(set(shared.values())) == 1 and len(shared["HDT"]) == 12  # the shared DT: one model, one digest
    assert models["PDT (prompt-tuning)"][pretrain["PDT (prompt-tuning)"]]["digest"] != shared["HDT"]  # its own DT
    assert all(r["threads"] >= 1 and r["versions"]["torch"] for stages in models.values() for p in stages.values()
               for r in p["runs"])
    lfo = result["results"]["HDT [reward]"]["meta-lfo"]
    assert {r["models"] for r in lfo} == {models_digest(models["HDT"])}  # what each result was measured on
    assert measured_seconds(result)["total"] > measured_seconds(result)["offline"] > 0
    for figure in ("lfo_success_vs_episodes.png", "lfo_per_task.png", "il_success_vs_updates.png", "tsne_adapters.png"):
        assert (out / figure).stat().st_size > 5_000, figure
    assert result["meta"]["tsne"]["tasks"] == 70  # every task with a demo, the new-starts ones too
    probe = result["meta"]["goal_probe"]  # how well the adapters and the demo's end give held-out goals
    assert set(probe) == {"generated adapters", "demo's last observation"}
    for errors in probe.values():
        assert {"train_loo", "validation", "test", "new-starts"} <= set(errors)
        assert all(errors[g] >= 0 for g in ("train_loo", "test", "new-starts"))
    root = run_dir / "pointmaze-goal-observable-tiny"  # no logger shared by models or methods:
    assert not (root / "logs").exists()  # every stage logs beside its checkpoint, under its own name
    for directory in [*(root / "checkpoints").iterdir(), *(root / "adapt").iterdir()]:
        stages = {p.name.removesuffix(".pt") for p in directory.rglob("*.pt")
                  if not p.name.endswith(".prev.pt") and not p.name.startswith("frames-")}
        if stages:  # the no-FT directories train nothing
            assert {p.name for p in (directory / "logs" / "scalars").iterdir()} == stages, directory.name
    assert any((root / "adapt").glob("meta-lfo-*/logs/scalars/meta_lfo-*/loss.csv"))
    table = (out / "table.md").read_text()
    assert "| HDT | reward |" in table and "Test meta-LfO" in table and "Validation" not in table
    assert "Goal probe" in table and "| generated adapters |" in table
    assert f"models (weights digest; trained with): HDT: {pretrain['HDT'].split('/')[0]} {shared['HDT']} (" in table


def test_rerun_trains_nothing_and_gives_the_same_rows(run):
    run_dir, first = run
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json"
    first_result = json.loads(out.read_text())
    rows = first_result["rows"]
    again = reproduce(run_dir)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "iterations in" not in again.stderr  # every stage and result read back
    assert json.loads(out.read_text())["rows"] == rows
    assert measured_seconds(json.loads(out.read_text())) == measured_seconds(first_result)  # cost as measured
    assert first.stdout.split("wall time")[1].split("\n", 1)[1] == again.stdout.split("wall time")[1].split("\n", 1)[1]


def test_docs_take_only_the_methods_a_run_measured(run, tmp_path):
    run_dir, _ = run  # its run directory holds every method's rows
    for method, overrides in (("dt", ["lfo.collector_workers=1"]), ("hdt", [])):  # both read back from the run
        proc = reproduce(run_dir, "--methods", method, "--docs", str(tmp_path), *overrides)  # directory
        assert proc.returncode == 0, proc.stderr[-3000:]
        stored = json.loads((tmp_path / "pointmaze-goal-observable-tiny-test.json").read_text())
        if method == "dt":  # the earlier runs' other methods stayed out, and no t-SNE was drawn by this run
            assert {r["method"] for r in stored["rows"]} == {"DT (full fine-tuning)"}
            assert not list(tmp_path.glob("*tsne*"))
    assert {r["method"] for r in stored["rows"]} == {"DT (full fine-tuning)", "HDT"}
    assert (tmp_path / "pointmaze-goal-observable-tiny-test-tsne_adapters.png").is_file() and stored["meta"]["goal_probe"]
    # what each row's settings ran with (collector_workers is in no key)
    settings = {row["method"]: stored["meta"][SETTINGS][row["label"]] for row in stored["rows"]}
    ran = ("no-ft-train", "meta-il", "meta-lfo")
    assert settings["DT (full fine-tuning)"] == {s: ["lfo.collector_workers=1"] for s in ran}
    assert settings["HDT"] == {s: [] for s in ran}
    assert "preset **differ by row**: DT" in (tmp_path / "pointmaze-goal-observable-tiny-test.md").read_text()
    run_table = json.loads((run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json").read_text())
    assert len(run_table["rows"]) == len(METHODS) * len(LFO_RULES)  # the run directory keeps every method


def test_summary_reads_stored_rows(run, tmp_path):
    run_dir, _ = run
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json"
    (tmp_path / "x.json").write_text(out.read_text())
    rows = summary_rows(tmp_path, "pointmaze")
    assert len(rows) == len(METHODS) * len(LFO_RULES) and set(rows[0]) == set(ROW_KEYS)
    assert summary_rows(tmp_path, "metaworld-ml45") == []
    proc = subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--summary", "--json"],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0 and isinstance(json.loads(proc.stdout)["rows"], list)
    stored = {(r["observation"], r["split"]) for r in json.loads(proc.stdout)["rows"] if r["suite"] == "pointmaze"}
    text = subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--summary"], capture_output=True, text=True,
                          timeout=120).stdout
    for observation, split in stored:  # one table per stored comparison, headed by what it is of
        assert f"## pointmaze, {observation}, small scale, {split} tasks" in text
    other = subprocess.run([sys.executable, "-m", "torchrl_hdt.reproduce", "--summary", "--json",
                            "--docs", str(tmp_path)], capture_output=True, text=True, timeout=120)
    assert json.loads(other.stdout)["rows"] == rows  # another directory's stored tables, its rows only


def test_explore_rolls_out_each_exploration_with_the_trained_models(run):
    run_dir, proc = run
    assert proc.returncode == 0, proc.stderr[-3000:]
    extra = ["--methods", "hdt", "hdt-rand", "--explore", "greedy", "uniform:0.5", "gaussian:0.3",
             "--explore-episodes", "3"]
    out = run_dir / "pointmaze-goal-observable-tiny" / "results-test"
    rows = json.loads((out / "results.json").read_text())["rows"]
    first = reproduce(run_dir, *extra)
    assert first.returncode == 0, first.stderr[-3000:]
    assert "iterations in" not in first.stderr  # the run's models: nothing trained
    result = json.loads((out / "exploration.json").read_text())["results"]
    assert set(result) == {"HDT", "HDT-Rand"}
    for per_task in result.values():
        assert list(per_task) == ["s3_2-g1_1"]
        spread = per_task["s3_2-g1_1"]
        assert list(spread) == ["greedy", "uniform:0.5", "gaussian:0.3"]
        assert all(len(r["return"]) == len(r["success"]) == 3 for r in spread.values())
    text = (out / "exploration.md").read_text()
    assert text.count("| gaussian:0.3 |") == 2 and "### HDT-Rand" in text
    again = reproduce(run_dir, *extra)  # read back, the same numbers
    assert again.returncode == 0 and json.loads((out / "exploration.json").read_text())["results"] == result
    assert json.loads((out / "results.json").read_text())["rows"] == rows  # the comparison is left alone


@pytest.mark.parametrize("extra, message", [
    (["--methods", "hdt", "sac"], "unknown method 'sac'"), (["--rules", "best"], "unknown meta-LfO rule"),
    (["--suite", "nope"], "unknown suite"), (["--tasks", "s3_3-g1_1"], "are not test tasks"),
    (["--seeds", "0", "0"], "repeats"), (["--tasks", "s3_2-g1_1,s3_2-g1_1"], "--tasks repeats"),
    (["--split", "validation", "s3_2-g1_1"], "unrecognised arguments ['s3_2-g1_1']"), (["--offline-seeds", "1", "1"], "repeats"),
    (["--offline-seeds", "-1"], "must be >= 0"), (["--explore", "greedy", "--offline-seeds", "0", "1"], "offline seed 0"), (["lfo.train_on=best"], "lfo.train_on must be one of"), (["lfo.nope=1"], "lfo.nope"),
    (["lfo.lr=fast"], "lfo.lr takes a float"), (["--explore", "greedy", "uniform:2"], "lfo.eps"),
    (["--explore", "uniform:0.2"], "list greedy"), (["--explore", "greedy", "--methods", "bc"], "DT-based"),
    (["--suite", "metaworld-ml45", "--split", "new-starts"], "has no new-starts tasks")])
def test_bad_options_fail_at_once(tmp_path, extra, message):
    proc = reproduce(tmp_path, *extra)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert not any(tmp_path.iterdir())  # nothing started


def test_a_second_process_on_the_run_directory_refuses_at_once(tmp_path):
    from torchrl_hdt.lock import lock_directory

    with lock_directory(tmp_path / "pointmaze-goal-observable-tiny", "run directory"):
        proc = reproduce(tmp_path)
    assert proc.returncode != 0
    assert "in use by PID" in proc.stderr and "Traceback" not in proc.stderr
    assert "torchrun --standalone --nproc_per_node N -m torchrl_hdt.reproduce" in proc.stderr  # how to share it


def test_tasks_may_be_listed_with_commas_or_spaces(tmp_path):
    """``--tasks a,b`` and ``--tasks a b`` plan the same tasks, in the order given (a space-separated
    list used to keep its first name and drop the others without a word)."""
    from torchrl_hdt.reproduce import parse_args, plan

    names = ["s3_2-g4_4", "s3_2-g1_1", "s4_5-g3_2"]
    planned = [plan(parse_args(["--run-dir", str(tmp_path), "--tasks", *t])).tasks
               for t in ([",".join(names)], names, [names[0], ",".join(names[1:])])]
    assert planned == [names] * 3
    assert not any(tmp_path.iterdir())


def test_the_ml45_cpu_scale_plans_its_own_run_directory(tmp_path):
    """--scale ml45-cpu: the preset of that name, the small models, its own run directory."""
    from torchrl_hdt.reproduce import parse_args, plan

    p = plan(parse_args(["--suite", "metaworld-ml45", "--scale", "ml45-cpu", "--run-dir", str(tmp_path)]))
    assert p.base.offline.pretrain_iterations == 400 and p.base.model == "hdt-small"
    assert p.root.name == "metaworld-ml45-goal-hidden-ml45-cpu" and len(p.tasks) == 5
    one_goal = plan(parse_args(["--suite", "metaworld-ml45-one-goal", "--scale", "ml45-cpu", "--split", "validation",
                                "--run-dir", str(tmp_path)]))
    assert one_goal.root.name == "metaworld-ml45-one-goal-goal-hidden-ml45-cpu"  # never the other suite's
    assert one_goal.suite.goals == "per-task" and len(one_goal.tasks) == 9
    assert not any(tmp_path.iterdir())  # planning writes nothing


def test_an_override_a_meta_lfo_rule_would_replace_is_refused(tmp_path):
    """The rules set lfo.train_on / imitate_exploration / greedy_episodes: overriding one of them
    to another value fails at once (it used to be dropped silently); the rule's own value, other
    lfo settings, or no meta-LfO setting pass."""
    from torchrl_hdt.reproduce import parse_args, plan

    def planned(*extra):
        return plan(parse_args(["--run-dir", str(tmp_path), *extra]))

    for override, rules in (("lfo.imitate_exploration=false", ["reward"]), ("lfo.train_on=all", ["reward"]),
                            ("lfo.imitate_exploration=selected", ["reward", "success"]),
                            ("lfo.greedy_episodes=2", ["paper"])):
        with pytest.raises(ValueError, match=f"conflicts with the meta-LfO rule '{rules[-1]}'"):
            planned("--rules", *rules, override)
    assert planned("lfo.imitate_exploration=selected", "lfo.keep_best=true").base.lfo.keep_best
    assert planned("--settings", "meta-il", "lfo.train_on=all").base.lfo.train_on == "all"
    assert not any(tmp_path.iterdir())  # planning writes nothing


def test_offline_seeds_draw_data_and_models_anew_and_pool_them_into_one_row(tmp_path):
    extra = ["--methods", "hdt-rand", "--settings", "meta-il", "--offline-seeds", "0", "1"]
    first = reproduce(tmp_path, *extra)
    assert first.returncode == 0, first.stderr[-3000:]
    root = tmp_path / "pointmaze-goal-observable-tiny"
    assert (root / "data" / "meta.json").is_file() and (root / "data-seed1" / "meta.json").is_file()
    data = [json.loads((root / d / "meta.json").read_text())["seed"] for d in ("data", "data-seed1")]
    assert data == [0, 1]
    result = json.loads((root / "results-test" / "results.json").read_text())
    (row,) = result["rows"]
    assert row["offline_seeds"] == [0, 1] and row["seeds"] == [0, 1]
    il = result["results"]["HDT-Rand"]["meta-il"]
    assert sorted((r["offline_seed"], r["seed"]) for r in il) == [(0, 0), (0, 1), (1, 0), (1, 1)]
    by_model = [[r["after"] for r in il if r["offline_seed"] == m] for m in (0, 1)]
    means = [sum(v) / len(v) for v in by_model]
    assert row["meta_il_std"] == pytest.approx(abs(means[0] - means[1]) / 2, abs=1e-4)  # over the models
    assert len([k for k in result["meta"]["offline_seconds"]["HDT-Rand"] if k.startswith("pretrain-")]) == 2
    assert "x offline 0, 1 (± over models)" in (root / "results-test" / "table.md").read_text()
    again = reproduce(tmp_path, *extra)  # both models and all four results read back
    assert again.returncode == 0 and "iterations in" not in again.stderr
    assert json.loads((root / "results-test" / "results.json").read_text())["rows"] == result["rows"]


def test_the_train_column_is_seed_0s_whatever_seeds_a_process_runs(run, tmp_path):
    run_dir, _ = run  # a copy, so this run's rows stay out of the module's run directory
    shutil.copytree(run_dir, tmp_path / "run")
    root = tmp_path / "run" / "pointmaze-goal-observable-tiny"
    proc = reproduce(tmp_path / "run", "--seeds", "1", "--methods", "hdt", "--settings", "meta-il")
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "iterations in" not in proc.stderr  # seed 1's meta-IL and seed 0's Train read back
    test_tasks = {d.name for d in root.glob("adapt/meta-il-*/*")}  # "logs" too
    train_tasks = [d for d in root.glob("adapt/no-ft-*/*") if d.name not in test_tasks]
    assert train_tasks and all(sorted(p.name for p in d.iterdir()) == ["seed0"] for d in train_tasks)
    rows = json.loads((root / "results-test" / "results.json").read_text())["rows"]
    first = json.loads((run_dir / "pointmaze-goal-observable-tiny" / "results-test" / "results.json").read_text())
    (seed_1,) = [r for r in rows if r["method"] == "HDT" and r["seeds"] == [1]]  # its meta-IL-only row
    assert {seed_1["train"]} == {r["train"] for r in first["rows"] if r["method"] == "HDT"}
