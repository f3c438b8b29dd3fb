"""The stored comparison: runs of method subsets merge into one table; tables and figures written."""
import json

import pytest

from torchrl_hdt.train.comparison import (SETTINGS, labels, measured_seconds, merge_comparisons, update_comparison,
                                          write_comparison)
from torchrl_hdt.train.runner import TaskResult
from torchrl_hdt.train.tables import summarize_row

META = dict(suite="pointmaze", observation="goal-hidden", scale="small", split="test")


def comparison(methods: dict[str, float], machine: str, tasks=("t1", "t2"), seeds=(0, 1),
               settings=("meta-il", "meta-lfo")) -> dict:
    """One run's comparison: per method label, every (task, seed) meta-LfO result succeeds at
    ``after``; a setting not in ``settings`` did not run (no results)."""
    rows, results = [], {}
    for label, after in methods.items():
        lfo = [TaskResult(t, s, "meta-lfo", 0.1, after, first_success=3, curve=[(10, 0.2), (20, after)], wall_s=2.0)
               for t in tasks for s in seeds]
        il = [TaskResult(t, s, "meta-il", 0.1, after, curve=[(0, 0.1), (5, 0.3), (50, after)], wall_s=1.0)
              for t in tasks for s in seeds]
        ran = {k: v if k in settings else [] for k, v in (("meta-lfo", lfo), ("meta-il", il))}
        rows.append({**summarize_row(ran, method=label, rule="reward", **META), "label": label})
        results[label] = {k: [r.to_dict() for r in v] for k, v in ran.items()}
    meta = dict(META, tasks=list(tasks), machines={m: machine for m in methods}, wall_time_s={m: 1.0 for m in methods},
                train_tasks_evaluated={m: [] for m in methods}, tsne=None)
    return {"meta": meta, "rows": rows, "results": results}


def test_a_table_without_meta_lfo_results_has_no_per_task_meta_lfo_section(tmp_path):
    il_only = comparison({"BC": 0.7}, "cpu")
    il_only["results"]["BC"].pop("meta-lfo")
    assert "Per task, meta-LfO" not in write_comparison(il_only, tmp_path / "il")
    assert "| t1 | 0.10 → 0.70" in write_comparison(comparison({"BC": 0.7}, "cpu"), tmp_path / "both")


def test_a_later_run_replaces_its_methods_and_keeps_the_others():
    old = comparison({"HDT": 0.5, "PDT": 0.4}, "cpu A")
    new = comparison({"PDT": 0.9, "BC": 0.7}, "cpu B", tasks=("t2", "t3"))
    merged = merge_comparisons(old, new)
    assert labels(merged) == ["HDT", "PDT", "BC"]
    by_label = {r["label"]: r for r in merged["rows"]}
    assert by_label["HDT"]["meta_lfo"] == 0.5 and by_label["PDT"]["meta_lfo"] == 0.9 and by_label["BC"]["meta_lfo"] == 0.7
    assert merged["results"]["PDT"] == new["results"]["PDT"] and merged["results"]["HDT"] == old["results"]["HDT"]
    assert merged["meta"]["machines"] == {"HDT": "cpu A", "PDT": "cpu B", "BC": "cpu B"}
    assert merged["meta"]["tasks"] == ["t1", "t2", "t3"]


def test_comparisons_of_different_splits_or_suites_do_not_merge():
    for key, value in (("split", "validation"), ("observation", "goal-observable"), ("suite", "metaworld-ml45")):
        other = comparison({"HDT": 0.5}, "cpu")
        other["meta"][key] = value
        with pytest.raises(ValueError, match=key):
            merge_comparisons(comparison({"BC": 0.5}, "cpu"), other)


def test_a_comparison_stored_before_labels_and_machines_per_method_still_merges():
    old = comparison({"HDT [reward]": 0.5}, "cpu A")
    for row in old["rows"]:
        del row["label"]
    machines = old["meta"].pop("machines")
    old["meta"]["machine"] = machines["HDT [reward]"]
    old["meta"]["train_tasks_evaluated"] = ["t9"]  # one list for the run's every method
    merged = merge_comparisons(old, comparison({"BC": 0.7}, "cpu B"))
    assert labels(merged) == ["HDT [reward]", "BC"]
    assert merged["meta"]["machines"] == {"HDT [reward]": "cpu A", "BC": "cpu B"}
    assert merged["meta"]["train_tasks_evaluated"] == {"HDT [reward]": ["t9"], "BC": []}


def test_written_tables_and_figures_name_every_machine(tmp_path):
    merged = merge_comparisons(comparison({"HDT": 0.5}, "cpu A"), comparison({"BC": 0.7}, "cpu B"))
    text = write_comparison(merged, tmp_path, stem="pm")
    assert "HDT: cpu A; BC: cpu B" in text and "| HDT | reward |" in text and "| BC | reward |" in text
    stored = json.loads((tmp_path / "pm.json").read_text())
    assert labels(stored) == ["HDT", "BC"] and set(stored["per_task"]) == {"HDT", "BC"}
    assert (tmp_path / "pm.md").read_text() == text
    for figure in ("lfo_success_vs_episodes", "lfo_per_task", "il_success_vs_updates"):
        assert (tmp_path / f"pm-{figure}.png").stat().st_size > 5_000, figure
    assert not (tmp_path / "pm-lfo_returns_vs_episodes.png").exists()  # no result kept an online history


def test_online_histories_are_drawn_when_results_keep_them(tmp_path):
    run = comparison({"HDT": 0.5}, "cpu A")
    for r in run["results"]["HDT"]["meta-lfo"]:
        r["online"] = [{"episodes": 10, "return": 5.0, "greedy_return": 7.0}, {"episodes": 20, "return": 6.0}]
    write_comparison(run, tmp_path, stem="pm")
    assert (tmp_path / "pm-lfo_returns_vs_episodes.png").stat().st_size > 5_000


def test_update_merges_into_what_the_directory_holds(tmp_path):
    first, _ = update_comparison(comparison({"HDT": 0.5}, "cpu A"), tmp_path)
    assert labels(first) == ["HDT"] and (tmp_path / "table.md").is_file() and (tmp_path / "results.json").is_file()
    second, text = update_comparison(comparison({"BC": 0.7}, "cpu B"), tmp_path)
    assert labels(second) == ["HDT", "BC"] and "| HDT |" in text
    assert labels(json.loads((tmp_path / "results.json").read_text())) == ["HDT", "BC"]
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(ValueError, match="rm "):
        update_comparison(comparison({"BC": 0.7}, "cpu B"), tmp_path)


def test_a_run_of_other_settings_joins_the_methods_row():
    """--settings meta-lfo after --settings meta-il: one row with both columns, recomputed."""
    both = comparison({"HDT": 0.5}, "cpu A")
    il_only, lfo_only = json.loads(json.dumps(both)), json.loads(json.dumps(both))
    del il_only["results"]["HDT"]["meta-lfo"]
    lfo_only["results"]["HDT"]["meta-il"] = []  # the setting did not run
    for part in (il_only, lfo_only):
        part["rows"] = [{**summarize_row({k: [TaskResult(**r) for r in v] for k, v in part["results"]["HDT"].items()},
                                         method="HDT", rule="reward", **META), "label": "HDT"}]
    assert il_only["rows"][0]["meta_lfo"] is None and lfo_only["rows"][0]["meta_il"] is None
    merged = merge_comparisons(il_only, lfo_only)
    assert merged["rows"][0]["meta_il"] == 0.5 and merged["rows"][0]["meta_lfo"] == 0.5
    assert {k: merged["rows"][0][k] for k in ("meta_il", "meta_lfo", "no_ft")} == \
        {k: both["rows"][0][k] for k in ("meta_il", "meta_lfo", "no_ft")}


def test_the_table_names_each_rows_seeds_and_gives_no_spread_over_one(tmp_path):
    merged = merge_comparisons(comparison({"HDT": 0.5}, "cpu A"), comparison({"DT": 0.6}, "cpu B", seeds=(0,)))
    text = write_comparison(merged, tmp_path)
    title, hdt, dt = text.splitlines()[0], *(next(line for line in text.splitlines() if line.startswith(f"| {m} |"))
                                            for m in ("HDT", "DT"))
    assert "seeds [0, 1] (each row's: its seeds column)" in title
    assert "| 0, 1 |" in hdt and "0.50 ± 0.00" in hdt
    assert "| 0 |" in dt and "0.60 |" in dt and "±" not in dt


def test_a_row_measured_on_two_machines_names_both():
    old = comparison({"HDT": 0.5}, "cpu A")
    new = comparison({"HDT": 0.9}, "cpu B")
    del new["results"]["HDT"]["meta-lfo"]  # a --settings meta-il run: meta-LfO kept from cpu A
    merged = merge_comparisons(old, new)
    assert merged["meta"]["machines"]["HDT"] == "cpu B (meta-il); cpu A (meta-lfo)"
    new["rows"][0]["rule"] = None  # what a meta-IL-only run writes: the kept meta-LfO's rule stays
    assert merge_comparisons(old, new)["rows"][0]["rule"] == "reward"
    assert merge_comparisons(old, comparison({"HDT": 0.9}, "cpu B"))["meta"]["machines"]["HDT"] == "cpu B"


def test_no_ft_comes_from_the_setting_with_more_seeds():
    il = [TaskResult("t1", s, "meta-il", 0.1 * (s + 1), 0.5) for s in (0, 1, 2)]
    lfo = [TaskResult("t1", 0, "meta-lfo", 0.9, 0.9, first_success=1, curve=[(10, 0.9)])]
    row = summarize_row({"meta-il": il, "meta-lfo": lfo}, method="HDT", **META)
    assert row["no_ft"] == 0.2 and row["no_ft_std"] is not None and row["meta_lfo_std"] is None
    assert row["seeds"] == [0, 1, 2]
    assert summarize_row({"meta-il": il[:1], "meta-lfo": lfo}, method="HDT", **META)["no_ft"] == 0.9


def test_the_measured_cost_counts_a_shared_checkpoint_and_result_once_and_survives_merges(tmp_path):
    old = comparison({"HDT": 0.5, "DT": 0.4}, "cpu")  # 2 tasks x 2 seeds: 4 s of meta-IL, 8 s of meta-LfO each
    old["meta"]["offline_seconds"] = {"HDT": {"pretrain-a/pretrain": 60.0, "hypernet-b/hypernet": 30.0},
                                      "DT": {"pretrain-a/pretrain": 60.0}}
    old["meta"]["adaptation_seconds"] = {"HDT": 1.0}  # how tables stored it before: dropped on merge
    new = comparison({"BC": 0.7}, "cpu")
    new["meta"]["offline_seconds"] = {"BC": {"bc-c/offline-bc": 5.0}}
    merged = merge_comparisons(old, new)
    cost = measured_seconds(merged)
    assert {k: cost[k] for k in ("offline", "adaptation", "total")} == {"offline": 95.0, "adaptation": 36.0, "total": 131.0}
    assert cost["per_method"]["DT"] == {"offline": 60.0, "adaptation": 12.0} and "adaptation_seconds" not in merged["meta"]
    text = write_comparison(merged, tmp_path)
    assert "offline stages 95.0 (each checkpoint once), adaptation 36.0 (every (task, seed) result once), total 131.0" in text
    assert "{'HDT': (90.0, 12.0), 'DT': (60.0, 12.0), 'BC': (5.0, 12.0)}" in text
    # a second meta-LfO rule's row of one method shares its meta-IL results: counted once
    twin = comparison({"HDT [success]": 0.6}, "cpu")
    twin["rows"][0]["method"] = "HDT"  # its offline stages are HDT's
    twin["results"]["HDT [success]"]["meta-il"] = merged["results"]["HDT"]["meta-il"]
    twin_cost = measured_seconds(merge_comparisons(merged, twin))
    assert twin_cost["adaptation"] == 36.0 + 8.0 and twin_cost["per_method"]["HDT [success]"]["offline"] == 90.0
    new["meta"]["offline_seconds"] = {"BC": {"bc-c/offline-bc": None}}  # a checkpoint from before the record
    assert measured_seconds(merge_comparisons(old, new))["offline"] is None
    # ... unless another method recorded the same checkpoint's time: DT read HDT's DT back
    old["meta"]["offline_seconds"]["DT"] = {"pretrain-a/pretrain": None}
    assert measured_seconds(old)["per_method"]["DT"]["offline"] == 60.0 and measured_seconds(old)["offline"] == 90.0
    old["meta"]["offline_seconds"]["HDT"]["pretrain-a/pretrain"] = None  # nobody recorded it
    assert measured_seconds(old)["offline"] is None and measured_seconds(old)["per_method"]["DT"]["offline"] is None
    del new["meta"]["offline_seconds"]  # a table stored before the record: no offline cost for BC
    cost = measured_seconds(merge_comparisons(old, new))
    assert cost["offline"] is None and cost["total"] is None and cost["adaptation"] == 36.0
    assert "not recorded for every method" in write_comparison(merge_comparisons(old, new), tmp_path / "old")


def test_the_goal_probe_is_tabled_and_kept_by_a_run_without_one(tmp_path):
    old = comparison({"HDT": 0.5}, "cpu")
    old["meta"]["goal_probe"] = {"generated adapters": {"alpha": 1.0, "train_loo": 0.4, "test": 2.5,
                                                        "chance": {"train_loo": 2.0, "test": 2.6}}}
    merged = merge_comparisons(old, comparison({"BC": 0.7}, "cpu"))
    assert merged["meta"]["goal_probe"] == old["meta"]["goal_probe"]
    text = write_comparison(merged, tmp_path)
    assert "| features | train_loo | test |" in text and "| generated adapters | 0.40 (chance 2.00) | 2.50 (chance 2.60) |" in text
    assert "Goal probe" not in write_comparison(comparison({"BC": 0.7}, "cpu"), tmp_path / "none")


def test_the_table_says_which_overrides_each_rows_settings_ran_with(tmp_path):
    """Rows measured with other settings are named, a joined row keeping its kept setting's."""
    def run(methods, overrides, settings=("meta-il", "meta-lfo")):
        part = comparison(methods, "cpu", settings=settings)
        part["meta"][SETTINGS] = {label: {s: list(overrides) for s in settings} for label in methods}
        return part

    same = merge_comparisons(run({"HDT": 0.5}, ["lfo.lr=1e-3"]), run({"DT": 0.6}, ["lfo.lr=1e-3"]))
    assert "preset, every row: `lfo.lr=1e-3`\n" in write_comparison(same, tmp_path / "same")
    merged = merge_comparisons(same, run({"HDT": 0.7}, ["lfo.lr=1e-4"], settings=("meta-lfo",)))
    assert merged["meta"][SETTINGS]["HDT"] == {"meta-il": ["lfo.lr=1e-3"], "meta-lfo": ["lfo.lr=1e-4"]}
    text = write_comparison(merged, tmp_path / "mixed")
    assert ("**differ by row**: HDT: meta-lfo `lfo.lr=1e-4`, meta-il `lfo.lr=1e-3`; "
            "DT: meta-lfo `lfo.lr=1e-3`, meta-il `lfo.lr=1e-3`") in text
    unrecorded = comparison({"PDT": 0.4}, "cpu")  # stored before the record
    assert "PDT: meta-lfo not recorded, meta-il not recorded" in write_comparison(
        merge_comparisons(merged, unrecorded), tmp_path / "old")
    assert "every row: none" in write_comparison(run({"BC": 0.5}, []), tmp_path / "none")


def test_a_row_keeps_its_other_settings_only_from_the_same_offline_checkpoints():
    """A meta-LfO run on retrained models replaces the row whole: its kept meta-IL results were
    measured on other models; on the same checkpoints (or unrecorded ones) it joins them."""
    def run(after, checkpoint, settings=("meta-il", "meta-lfo")):
        part = comparison({"HDT": after}, "cpu", settings=settings)
        if checkpoint is not None:
            part["meta"]["offline_seconds"] = {"HDT": {f"hypernet-{checkpoint}/hypernet": 30.0}}
        return part

    old = run(0.5, "a")
    same = merge_comparisons(old, run(0.9, "a", settings=("meta-lfo",)))
    assert same["results"]["HDT"]["meta-il"] == old["results"]["HDT"]["meta-il"] and same["rows"][0]["meta_il"] == 0.5
    retrained = merge_comparisons(old, run(0.9, "b", settings=("meta-lfo",)))
    assert retrained["results"]["HDT"]["meta-il"] == [] and retrained["rows"][0]["meta_il"] is None
    assert retrained["rows"][0]["meta_lfo"] == 0.9 and retrained["meta"]["offline_seconds"]["HDT"] == {
        "hypernet-b/hypernet": 30.0}
    unrecorded = merge_comparisons(run(0.5, None), run(0.9, "b", settings=("meta-lfo",)))
    assert unrecorded["rows"][0]["meta_il"] == 0.5  # a table stored before the record cannot tell: joined


def test_a_row_keeps_its_other_settings_only_from_the_same_models_under_one_key(tmp_path):
    """The same checkpoint key retrained elsewhere (thread count, CPU kernels, precision) is another
    model: a row joins the old one's settings only where the stored digests agree, and the table
    names each stage's digest and where it trained."""
    def run(after, digest, settings=("meta-il", "meta-lfo")):
        part = comparison({"HDT": after}, "cpu", settings=settings)
        part["meta"]["offline_seconds"] = {"HDT": {"hypernet-a/hypernet": 30.0}}
        if digest is not None:
            part["meta"]["models"] = {"HDT": {"hypernet-a/hypernet": {"digest": digest, "runs": [
                {"iterations": [0, 10], "threads": 1, "cpu_capability": "AVX2", "versions": {"torch": "2.13.0"}}]}}}
        return part

    old = run(0.5, "0123456789ab")
    assert merge_comparisons(old, run(0.9, "0123456789ab", settings=("meta-lfo",)))["rows"][0]["meta_il"] == 0.5
    retrained = merge_comparisons(old, run(0.9, "ba9876543210", settings=("meta-lfo",)))
    assert retrained["rows"][0]["meta_il"] is None and retrained["results"]["HDT"]["meta-il"] == []
    assert retrained["meta"]["models"]["HDT"]["hypernet-a/hypernet"]["digest"] == "ba9876543210"
    assert merge_comparisons(run(0.5, None), run(0.9, "ba9876543210", settings=("meta-lfo",)))["rows"][0][
        "meta_il"] == 0.5  # stored before the digests: cannot tell, joined as before
    text = write_comparison(old, tmp_path)
    assert "hypernet-a 0123456789ab (1 thread, AVX2, torch 2.13.0)" in text


def test_rows_pooling_offline_models_spread_over_the_models_and_keep_it_through_merges(tmp_path):
    """Two models whose adaptation seeds disagree alike: the spread over models is 0, over seeds 0.5."""
    il = [TaskResult("t1", s, "meta-il", 0.0, 1.0 - s, offline_seed=m) for m in (0, 1) for s in (0, 1)]
    row = summarize_row({"meta-il": il}, method="HDT", **META)
    assert (row["meta_il"], row["meta_il_std"], row["seeds"], row["offline_seeds"]) == (0.5, 0.0, [0, 1], [0, 1])
    one_model = summarize_row({"meta-il": il[:2]}, method="HDT", **META)
    assert one_model["meta_il_std"] == 0.5 and one_model["offline_seeds"] == [0]
    stored = {"meta": dict(META, machines={"HDT": "cpu"}), "rows": [{**row, "label": "HDT"}],
              "results": {"HDT": {"meta-il": [r.to_dict() for r in il]}}}
    merged = merge_comparisons(comparison({"DT": 0.6}, "cpu"), stored)  # rows are recomputed from the results
    hdt = next(r for r in merged["rows"] if r["method"] == "HDT")
    assert hdt["meta_il_std"] == 0.0 and hdt["offline_seeds"] == [0, 1]
    line = next(x for x in write_comparison(merged, tmp_path).splitlines() if x.startswith("| HDT |"))
    assert "| 0, 1 x offline 0, 1 (± over models) |" in line
    old = [{k: v for k, v in r.to_dict().items() if k != "offline_seed"} for r in il[:2]]  # stored before the field
    assert summarize_row({"meta-il": [TaskResult(**r) for r in old]})["offline_seeds"] == [0]
