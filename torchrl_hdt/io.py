"""Atomic writes: the one way the project writes a file or a directory that others read.

Everything is written to a hidden temporary sibling (``.<name>.tmp-<hex>``) and renamed over the
target with ``os.replace`` only when complete, so a reader (or a resumed run) never sees half a
file, and a failed write (a full disk, Ctrl-C) removes its temporary. Stage checkpoints
(:mod:`torchrl_hdt.train.stage`), dataset parts, ``meta.json`` / ``stats.json`` and the reports
all go through :func:`atomic_path`; :func:`remove_stale` drops what a killed process left.

Examples:
    >>> import tempfile
    >>> from pathlib import Path
    >>> with tempfile.TemporaryDirectory() as d:
    ...     write_json(Path(d) / "a.json", {"x": 1})
    ...     with atomic_path(Path(d) / "a.json", previous=Path(d) / "a.prev.json") as tmp:
    ...         _ = tmp.write_text('{"x": 2}')
    ...     read_json(Path(d) / "a.json", "rewrite it"), read_json(Path(d) / "a.prev.json", "-")
    ({'x': 2}, {'x': 1})
"""
from __future__ import annotations

import json
import os
import shutil
import uuid
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

__all__ = ["atomic_path", "read_json", "remove_stale", "write_json", "write_text"]


def _remove(path: Path) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)


@contextmanager
def atomic_path(path: str | Path, previous: str | Path | None = None) -> Iterator[Path]:
    """Yields a temporary sibling of ``path`` to write (a file or a directory); when the block
    ends without error it replaces ``path``, else it is removed.

    Args:
        path: the final file or directory (a directory target must not exist yet).
        previous: where the current ``path`` is moved just before the new one replaces it (so the
            last two versions are kept).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{uuid.uuid4().hex}")
    try:
        yield tmp
        if previous is not None and path.exists():
            os.replace(path, previous)
        os.replace(tmp, path)
    except BaseException:
        _remove(tmp)
        raise


def remove_stale(directory: str | Path, name: str = "*") -> None:
    """Removes the temporaries an interrupted :func:`atomic_path` left for ``name`` (a glob) in
    ``directory``, and those of writers that stage inside them (TorchRL's ``Checkpoint``)."""
    directory = Path(directory)
    for pattern in (f".{name}.tmp-*", f"..{name}.tmp-*"):
        for stale in directory.glob(pattern):
            _remove(stale)


def write_text(path: str | Path, text: str) -> None:
    """Writes ``text`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text)


def write_json(path: str | Path, obj: dict) -> None:
    """Writes ``obj`` as JSON atomically."""
    write_text(path, json.dumps(obj, indent=1) + "\n")


def read_json(path: str | Path, remedy: str) -> dict:
    """Reads a JSON object written by :func:`write_json`.

    Raises:
        ValueError: if the file is not a JSON object (damaged), naming it and ``remedy``, what to do.
    """
    try:
        obj = json.loads(Path(path).read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path} is damaged (not valid JSON: {e}); {remedy}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"{path} is damaged (not a JSON object); {remedy}")
    return obj
