"""Runs the benchmarks and prints a table of ratios against their targets.

Usage (from the repository root)::

    python -m hdt_benchmarks.run                      # everything, a table
    python -m hdt_benchmarks.run --json               # one machine-readable JSON object on stdout
    python -m hdt_benchmarks.run --only train_step,mfu
    python -m hdt_benchmarks.run --smoke --json       # one tiny iteration of everything (CI)
    python -m hdt_benchmarks.run --save bench.json    # the table, and the JSON object into a file
    python -m hdt_benchmarks.run --only ddp --budget 180  # a time budget, where a benchmark takes one

Every figure is a ratio between two things measured in the same run on the same machine (see
:mod:`hdt_benchmarks.common`); absolute rates are reported beside them for context only.
Needs the ``bench`` extra (``pip install -e .[bench]``: Hugging Face ``transformers``, for
TorchRL's ``DTActor``).
"""
from __future__ import annotations

import argparse
import importlib
import inspect
import json
import os
import sys
import time
import traceback

if __package__ in (None, ""):  # ``python hdt_benchmarks/run.py``
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from hdt_benchmarks.common import DEFAULT_THREADS, machine_info, set_threads  # noqa: E402

#: runner name -> module; the order they run in
BENCHMARKS = {"train_step": "hdt_benchmarks.train_step", "mfu": "hdt_benchmarks.mfu",
              "finetune": "hdt_benchmarks.finetune", "rollout": "hdt_benchmarks.rollout",
              "collection": "hdt_benchmarks.collection", "levers": "hdt_benchmarks.levers",
              "ddp": "hdt_benchmarks.ddp", "multisync": "hdt_benchmarks.multisync"}
#: fields every benchmark's JSON carries besides its own
COMMON_FIELDS = ("seconds", "checks")


def _fmt(x: float) -> str:
    if x is None:
        return "-"
    return f"{x:.3g}" if abs(x) < 1000 else f"{x:,.0f}"


def table(results: dict) -> str:
    rows = [("benchmark", "metric", "value", "target", "result")]
    for name, res in results.items():
        if "error" in res:
            rows.append((name, "error", res["error"].splitlines()[-1][:60], "", "ERROR"))
            continue
        for c in res["checks"]:
            verdict = "skipped: " + c["skipped"] if c.get("skipped") else "pass" if c["pass"] else "miss"
            rows.append((name, c["metric"], _fmt(c["value"]), f"{c['op']} {_fmt(c['target'])}",
                         verdict))
        for suite, row in (res.get("suites") or {}).items():
            if isinstance(row, dict) and row.get("skipped"):
                rows.append((name, suite, row["skipped"][:60], "", "skipped"))
    widths = [max(len(r[i]) for r in rows) for i in range(5)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def levers_table(res: dict) -> str:
    precision = "bf16" if res.get("bf16") else "fp32"
    lines = [f"{'lever (eager ' + precision + ' step; speed-up = time without / with)':<58}" +
             "  ".join(f"{s:>8}" for s in res["sizes"])]
    for lever in res["levers"]:
        cells = [res["sizes"][s][lever]["speedup"] for s in res["sizes"]]
        lines.append(f"{lever:<58}" + "  ".join(
            f"{'skipped':>8}" if c is None else f"{c:>7.2f}x" for c in cells))
    for lever, row in res.get("hypernet", {}).items():
        lines.append(f"{'hypernet_' + lever + ' (fwd+bwd, small preset)':<58}{row['speedup']:>7.2f}x")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m hdt_benchmarks.run", description=__doc__.split("\n")[0])
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of the table")
    parser.add_argument("--only", default=None,
                        help=f"comma-separated benchmarks to run (default: all of {', '.join(BENCHMARKS)})")
    parser.add_argument("--save", default=None, help="also write the JSON object to this file")
    parser.add_argument("--smoke", action="store_true", help="one tiny iteration of everything")
    parser.add_argument("--repeats", type=int, default=None, help="timed rounds (default: per benchmark)")
    parser.add_argument("--budget", type=float, default=None,
                        help="seconds each benchmark that takes a budget (ddp) aims for (default: its own)")
    parser.add_argument("--threads", type=int, default=DEFAULT_THREADS, help="torch threads")
    args = parser.parse_args(argv)
    names = list(BENCHMARKS) if args.only is None else [n.strip() for n in args.only.split(",") if n.strip()]
    unknown = [n for n in names if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {unknown}; available: {', '.join(BENCHMARKS)}")
    set_threads(args.threads)
    results, ok = {}, True
    for name in names:
        start = time.perf_counter()
        if not args.json:
            print(f"[{name}] running...", file=sys.stderr, flush=True)
        try:
            bench = importlib.import_module(BENCHMARKS[name])
            kwargs = {"smoke": args.smoke, "repeats": args.repeats}
            if args.budget is not None and "budget_s" in inspect.signature(bench.run).parameters:
                kwargs["budget_s"] = args.budget
            res = bench.run(**kwargs)
        except Exception:  # noqa: BLE001 - reported, and the exit status says so
            res, ok = {"error": traceback.format_exc(), "checks": []}, False
        res["seconds"] = time.perf_counter() - start
        results[name] = res
        out = {"command": "python -m hdt_benchmarks.run " + " ".join(argv if argv is not None else sys.argv[1:]),
               "smoke": args.smoke, "machine": machine_info(), "benchmarks": results,
               "all_pass": ok and all(c["pass"] for r in results.values() for c in r["checks"]
                                      if not c.get("skipped"))}
        if args.save:  # after every benchmark: an interrupted run keeps what it measured
            with open(args.save, "w") as f:
                json.dump(out, f, indent=1, default=str)
    if args.json:
        print(json.dumps(out, indent=1, default=str))
    else:
        m = out["machine"]
        print(f"{m['cpu_model']}, {m['logical_cpus']} logical CPUs, torch {m['torch']} "
              f"({m['torch_threads']} threads), AMX bf16: {m['amx_bf16']}, "
              f"native bf16 (autocast pays): {m['bf16_is_fast']}, "
              f"load {m['load_avg_1min']}")
        print(table(results))
        if "levers" in results and "error" not in results["levers"]:
            print()
            print(levers_table(results["levers"]))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
