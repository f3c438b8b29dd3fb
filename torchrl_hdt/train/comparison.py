"""The reproduction's stored comparison (``results.json``): merged across runs of method subsets,
and rendered as the tables and figures.

A comparison is ``{"meta": ..., "rows": [...], "per_task": {...}, "results": {label: {setting:
[TaskResult dicts]}}}`` for one (suite, observation, scale, split). Running
``python -m torchrl_hdt.reproduce --methods bc`` after ``--methods hdt`` on the same run directory
(or with ``--docs`` into ``docs/results/reproduce/``) gives one table with both: a method's results,
by its label and setting, are replaced by the newer run's, the others kept (``--settings meta-lfo``
after ``--settings meta-il`` gives one row with both), and each row keeps the machine, wall time
and seeds it was measured with.

Examples:
    >>> old = {"meta": {"suite": "pointmaze", "observation": "goal-observable", "scale": "tiny",
    ...                 "split": "test", "machines": {"HDT": "cpu A"}},
    ...        "rows": [{"method": "HDT", "label": "HDT"}], "results": {"HDT": {}}}
    >>> new = {"meta": dict(old["meta"], machines={"BC": "cpu B"}),
    ...        "rows": [{"method": "BC", "label": "BC"}], "results": {"BC": {}}}
    >>> merged = merge_comparisons(old, new)
    >>> [r["label"] for r in merged["rows"]], merged["meta"]["machines"]
    (['HDT', 'BC'], {'HDT': 'cpu A', 'BC': 'cpu B'})
"""
from __future__ import annotations

import json
import shutil
from pathlib import Path

from torchrl_hdt.io import read_json, write_json, write_text
from torchrl_hdt.train.figures import plot_curves, plot_online_returns, plot_per_task
from torchrl_hdt.train.provenance import describe_runs
from torchrl_hdt.train.runner import TaskResult
from torchrl_hdt.train.tables import markdown_per_task, markdown_table, per_task, summarize_row

__all__ = ["merge_comparisons", "labels", "measured_seconds", "write_comparison", "update_comparison"]

#: what a comparison is of: only comparisons that agree on these merge
IDENTITY = ("suite", "observation", "scale", "split")
#: what a row says of itself besides its results (kept from the newer run when rows merge)
ROW_LABELS = ("suite", "observation", "scale", "method", "rule", "split", "finetuned", "finetuned_percent")
#: per-method dictionaries of ``meta`` (merged by label)
PER_METHOD = ("train_tasks_evaluated", "wall_time_s", "offline_seconds", "machines", "models")
#: ``meta[SETTINGS]``: per label, per setting that ran (``"meta-il"``, ``"meta-lfo"``...), the Hydra
#: overrides it ran with, so a table whose rows were measured with different settings says so
SETTINGS = "overrides_by_setting"


def labels(comparison: dict) -> list[str]:
    """The rows' labels (rows written before labels were stored: the results' keys, in order)."""
    return [row.get("label", label) for row, label in zip(comparison["rows"], comparison["results"])]


def merge_comparisons(old: dict, new: dict) -> dict:
    """``new`` over ``old``: rows, results and per-method metadata replaced by label, the rest of
    ``old`` kept (in its order, new labels after it). A run of some settings (``--settings
    meta-lfo``) keeps the old row's other settings only if both were measured on the same offline
    checkpoints (the method's ``meta["offline_seconds"]`` keys, where both recorded them) and the
    same models under them (``meta["models"]`` digests, where both recorded them: a model retrained
    under its key on another machine is another model); else the new row replaces the old one whole."""
    for key in IDENTITY:
        if old["meta"].get(key) != new["meta"].get(key):
            raise ValueError(f"cannot merge a comparison of {key}={old['meta'].get(key)!r} with one of "
                             f"{key}={new['meta'].get(key)!r}")
    old_meta, new_meta = _per_method(old), _per_method(new)
    rows = {label: {**row, "label": label} for label, row in zip(labels(old), old["rows"])}
    results = dict(old["results"])
    joined = {}  # label: (the settings the new run measured, the old run's settings it kept)
    for label, row in zip(labels(new), new["rows"]):
        checkpoints = [meta.get("offline_seconds", {}).get(row.get("method", label)) for meta in (old_meta, new_meta)]
        stored = [meta.get("models", {}).get(row.get("method", label)) or {} for meta in (old_meta, new_meta)]
        digests = [{stage: (p or {}).get("digest") for stage, p in models.items()} for models in stored]
        same_models = not all(digests) or digests[0] == digests[1]
        joins = label in rows and (None in checkpoints or set(checkpoints[0]) == set(checkpoints[1])) and same_models
        ran = {k: v for k, v in new["results"][label].items() if v}
        kept = [k for k, v in results[label].items() if v and k not in ran] if joins else []
        joined[label] = list(ran), kept
        results[label] = {**results[label], **ran} if joins else new["results"][label]
        before = rows.get(label, {}) if joins else {}  # a --settings meta-il run names no rule: the kept meta-LfO's stays
        rows[label] = {**summarize_row({k: [TaskResult(**r) for r in v] for k, v in results[label].items()},
                                       **{k: before.get(k) if row.get(k) is None else row.get(k) for k in ROW_LABELS}),
                       "label": label}
    meta = {**old_meta, **new_meta}
    for key in PER_METHOD:
        meta[key] = {**old_meta.get(key, {}), **new_meta.get(key, {})}
    for label, (ran, kept) in joined.items():  # a row whose settings were measured on two machines names both
        then, now = old_meta.get("machines", {}).get(label), new_meta.get("machines", {}).get(label)
        if then and now and then != now and kept:
            meta["machines"][label] = f"{now} ({', '.join(ran)}); {then} ({', '.join(kept)})"
    old_settings, new_settings = old_meta.get(SETTINGS, {}), new_meta.get(SETTINGS, {})
    meta[SETTINGS] = {**old_settings, **new_settings}
    for label, (_, kept) in joined.items():  # a joined row keeps the overrides of the settings it kept
        then = {k: v for k, v in old_settings.get(label, {}).items() if k in kept}
        meta[SETTINGS][label] = {**then, **new_settings.get(label, {})}
    meta.pop("adaptation_seconds", None)  # stored before it was derived from the results (measured_seconds)
    meta["tasks"] = list(dict.fromkeys([*old_meta.get("tasks", []), *new_meta.get("tasks", [])]))
    for key in ("tsne", "goal_probe"):  # drawn by the run that trained HDT: the newest such run's
        meta[key] = new_meta.get(key) or old_meta.get(key)
    return {"meta": meta, "rows": list(rows.values()), "results": {label: results[label] for label in rows}}


def _per_method(comparison: dict) -> dict:
    """``meta`` with every :data:`PER_METHOD` entry a dictionary by label (comparisons stored
    before had one ``machine`` and one ``train_tasks_evaluated`` list for the run's every method)."""
    meta = dict(comparison["meta"])
    if "machines" not in meta and "machine" in meta:
        meta["machines"] = meta["machine"]
    for key in PER_METHOD:
        if key in meta and not isinstance(meta[key], dict):
            meta[key] = {label: meta[key] for label in labels(comparison)}
    return meta


def _task_results(comparison: dict, setting: str) -> dict[str, list[TaskResult]]:
    return {label: [TaskResult(**r) for r in comparison["results"][label][setting]]
            for label in labels(comparison) if comparison["results"][label].get(setting)}


def measured_seconds(comparison: dict) -> dict:
    """What measuring a comparison cost, from what every part recorded when it ran (so a table
    rendered again from cached checkpoints and results still says it).

    Returns ``{"offline", "adaptation", "total", "per_method"}``: ``offline``, every offline
    stage's training time, each checkpoint counted once however many methods share it (``None``
    when a method's stages predate that record); ``adaptation``, every (task, seed) result's own
    ``wall_s``, each result once (rows of one method under several meta-LfO rules share their
    meta-IL results); a checkpoint one method read back from before the record takes the time
    another method of the table recorded for it; ``total``, their sum (``None`` with
    ``offline``); ``per_method``: ``{label: {"offline", "adaptation"}}`` (a shared pre-trained
    DT in each of its methods; the offline stages are recorded by method, ``row["method"]``, and
    shared by its rows of several rules).

    Examples:
        >>> result = lambda s: {"task": "t", "seed": 0, "setting": "meta-il", "wall_s": s}
        >>> cost = measured_seconds({"rows": [{"label": "HDT"}, {"label": "DT"}],
        ...     "results": {"HDT": {"meta-il": [result(20.0)]}, "DT": {"meta-il": [result(10.0)]}},
        ...     "meta": {"offline_seconds": {"HDT": {"pretrain-a/pretrain": 60.0, "hypernet-b/hypernet": 30.0},
        ...                                  "DT": {"pretrain-a/pretrain": 60.0}}}})
        >>> {k: cost[k] for k in ("offline", "adaptation", "total")}
        {'offline': 90.0, 'adaptation': 30.0, 'total': 120.0}
    """
    per_method, all_stages, all_results = {}, {}, {}
    recorded = comparison["meta"].get("offline_seconds", {})
    seconds = {}  # per checkpoint: its time as any method that trained it recorded it (the others read it back)
    for stages in recorded.values():
        for stage, s in stages.items():
            if seconds.get(stage) is None:
                seconds[stage] = s
    for label, row in zip(labels(comparison), comparison["rows"]):
        # by method: its rows of several rules share them
        stages = {stage: seconds[stage] for stage in recorded.get(row.get("method", label)) or {}}
        results = {json.dumps(r, sort_keys=True): r["wall_s"] for rs in comparison["results"][label].values() for r in rs}
        known = bool(stages) and None not in stages.values()
        per_method[label] = {"offline": round(sum(stages.values()), 1) if known else None,
                             "adaptation": round(sum(results.values()), 1)}
        all_stages.update(stages if known else {label: None})
        all_results.update(results)
    offline = None if None in all_stages.values() else round(sum(all_stages.values()), 1)
    adaptation = round(sum(all_results.values()), 1)
    return {"offline": offline, "adaptation": adaptation,
            "total": None if offline is None else round(offline + adaptation, 1), "per_method": per_method}


def _provenance(comparison: dict) -> str:
    meta = comparison["meta"]
    by_machine: dict[str, list[str]] = {}
    for label, machine in meta.get("machines", {}).items():
        by_machine.setdefault(machine, []).append(label)
    machines = (next(iter(by_machine)) if len(by_machine) == 1 else
                "; ".join(f"{', '.join(ls)}: {m}" for m, ls in by_machine.items()))
    cost = measured_seconds(comparison)
    recorded = cost["offline"] is not None
    offline_text = (f"{cost['offline']} (each checkpoint once)" if recorded else
                    "not recorded for every method (checkpoints written before the record)")
    per_method = {label: (c["offline"], c["adaptation"]) for label, c in cost["per_method"].items()}
    models = "; ".join(f"{label}: " + ", ".join(
        f"{stage.split('/')[0]} {(p or {}).get('digest') or 'unknown'} ({describe_runs((p or {}).get('runs'))})"
        for stage, p in stages.items()) for label, stages in meta.get("models", {}).items() if stages)
    models = f"models (weights digest; trained with): {models}; " if models else ""
    return (f"{machines}; {models}measured cost, as each part recorded it when it ran (s): offline stages "
            f"{offline_text}, adaptation {cost['adaptation']} (every (task, seed) result once), total "
            f"{cost['total'] if recorded else 'unknown'}; per method (offline stages, a shared pre-trained DT in "
            f"each; adaptation) (s): {per_method}; wall time of the last run over each method, cached parts "
            f"included (s): {meta.get('wall_time_s', {})}")


def _overrides_text(overrides: list[str] | None) -> str:
    return "not recorded" if overrides is None else " ".join(f"`{o}`" for o in overrides) or "none"


def _settings_text(comparison: dict) -> str:
    """The Hydra overrides each row's settings ran with (one line when every row shares them)."""
    recorded, preset = comparison["meta"].get(SETTINGS, {}), comparison["meta"]["scale"]
    by_row = {label: {setting: _overrides_text(recorded.get(label, {}).get(setting))
                      for setting, results in comparison["results"][label].items() if results}
              for label in labels(comparison)}
    texts = {text for settings in by_row.values() for text in settings.values()}
    if len(texts) <= 1:
        return f"Hydra overrides over the `{preset}` preset, every row: {texts.pop() if texts else 'none'}"
    return f"Hydra overrides over the `{preset}` preset **differ by row**: " + "; ".join(
        f"{label}: " + ", ".join(f"{setting} {text}" for setting, text in settings.items())
        for label, settings in by_row.items())


def _probe_text(probe: dict | None) -> str:
    """The goal probe (:func:`~torchrl_hdt.train.probe.goal_probe`) as a markdown table."""
    if not probe:
        return ""
    groups = [g for g in next(iter(probe.values())) if g not in ("alpha", "chance")]
    lines = ["| features | " + " | ".join(groups) + " |", "| --- |" + " --- |" * len(groups)]
    for kind, out in probe.items():
        lines.append(f"| {kind} | " + " | ".join(f"{out[g]:.2f} (chance {out['chance'][g]:.2f})" for g in groups) + " |")
    return ("\nGoal probe: mean distance (maze cells) between each task's goal and a ridge regression's "
            "prediction of it from the features, fit on the training tasks (train_loo: each predicted by the "
            "fit on the others); chance predicts the training tasks' mean goal\n\n" + "\n".join(lines) + "\n")


def _stored(directory: Path, stem: str) -> tuple[Path, Path]:
    """The comparison's JSON and markdown files in ``directory``."""
    return ((directory / f"{stem}.json", directory / f"{stem}.md") if stem
            else (directory / "results.json", directory / "table.md"))


def write_comparison(comparison: dict, directory: str | Path, stem: str = "", tsne: str | Path | None = None) -> str:
    """Writes the comparison, its markdown tables and its figures into ``directory`` (names
    ``results.json``, ``table.md``, ``lfo_success_vs_episodes.png``...; with ``stem``:
    ``<stem>.json``, ``<stem>.md``, ``<stem>-lfo_success_vs_episodes.png``...), ``tsne`` (a
    figure already drawn) copied beside them; returns the markdown."""
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)

    def path(name: str, ext: str) -> Path:
        return directory / (f"{stem}-{name}{ext}" if stem else f"{name}{ext}")

    meta = comparison["meta"]
    seeds = sorted({s for row in comparison["rows"] for s in row.get("seeds") or []})
    per_row = {tuple(row.get("seeds") or []) for row in comparison["rows"]}
    title = (f"{meta['suite']}-{meta['observation']}-{meta['scale']}, {meta['split']} tasks, seeds {seeds}"
             + (" (each row's: its seeds column)" if len(per_row) > 1 else ""))
    lfo, il = _task_results(comparison, "meta-lfo"), _task_results(comparison, "meta-il")
    tables = {label: per_task(rs) for label, rs in lfo.items()}
    if lfo:
        plot_curves(lfo, path("lfo_success_vs_episodes", ".png"), f"meta-LfO: {title}")
        plot_per_task(tables, path("lfo_per_task", ".png"), f"meta-LfO per task: {title}")
        if any(r.online for rs in lfo.values() for r in rs):  # results written since they keep it
            plot_online_returns(lfo, path("lfo_returns_vs_episodes", ".png"), f"meta-LfO returns: {title}")
    if any(len(r.curve) > 2 for rs in il.values() for r in rs):  # updates between before and after
        plot_curves(il, path("il_success_vs_updates", ".png"), f"meta-IL: {title}",
                    "adapter updates on the demonstration", "greedy success rate")
    if tsne is not None and Path(tsne).is_file() and Path(tsne) != path("tsne_adapters", ".png"):
        shutil.copyfile(tsne, path("tsne_adapters", ".png"))
    per_task_text = (f"Per task, meta-LfO: success before → after (data efficiency)\n\n{markdown_per_task(tables)}\n"
                     if tables else "")  # none where no method of the table adapts online (BC, TD3+BC)
    text = (f"# {title}\n\n{_provenance(comparison)}\n\n{_settings_text(comparison)}\n\n"
            f"{markdown_table(comparison['rows'])}\n\n"
            + per_task_text + _probe_text(meta.get("goal_probe")))
    json_path, md_path = _stored(directory, stem)
    write_json(json_path, {**comparison, "per_task": tables})
    write_text(md_path, text)
    return text


def update_comparison(new: dict, directory: str | Path, stem: str = "", tsne: str | Path | None = None) -> tuple[dict, str]:
    """Merges ``new`` into the comparison stored in ``directory`` (if any) and writes it back:
    ``(merged, markdown)``."""
    stored = _stored(Path(directory), stem)[0]
    remedy = f"remove it to start the table afresh (rm {stored})"
    merged = merge_comparisons(read_json(stored, remedy), new) if stored.is_file() else new
    return merged, write_comparison(merged, directory, stem, tsne)
