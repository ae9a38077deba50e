"""Checks shared by the stages' configs: finite numbers, ranges, writable output folders."""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def check_finite(cfg: Any, prefix: str = "") -> None:
    """ValueError naming the option (`--ppo.lr`) of any float in `cfg` that is NaN or infinite."""
    for f in dataclasses.fields(cfg):
        value = getattr(cfg, f.name)
        flag = f"{prefix}{f.name.replace('_', '-')}"
        if dataclasses.is_dataclass(value):
            check_finite(value, f"{flag}.")
        values = value if isinstance(value, tuple) else (value,)
        for v in values:
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"--{flag}: {v} is not a finite number")


def check_range(flag: str, value: float, lo: float | None = None, hi: float | None = None):
    """ValueError unless lo <= value <= hi (either bound may be None)."""
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        lo_s = "-inf" if lo is None else f"{lo:g}"
        hi_s = "inf" if hi is None else f"{hi:g}"
        raise ValueError(f"--{flag}: {value:g} is outside [{lo_s}, {hi_s}]")


def check_writable(path: Path, flag: str = "out") -> None:
    """ValueError, before any work, when `path` cannot be created or written to."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=path, prefix=".write-check-"):
            pass
    except OSError as e:
        raise ValueError(f"--{flag} {path} is not writable: {e.strerror or e}") from None


def _holds_files(path: Path) -> bool:
    return any(p.is_file() or p.is_symlink() for p in path.rglob("*"))


@contextmanager
def output_folder(path: Path, flag: str = "out") -> Iterator[Path]:
    """A run's output folder: checked writable (and created) before any work; if the run then
    fails before it wrote a file there, the folder it created is removed again, so a failed
    run leaves no empty folder behind that a later run would mistake for a used one."""
    path = Path(path)
    created = [p for p in (path, *path.parents) if not p.exists()]
    check_writable(path, flag)
    try:
        yield path
    except BaseException:
        if created and path.is_dir() and not _holds_files(path):
            shutil.rmtree(created[-1] if not _holds_files(created[-1]) else path)
        raise


# ----- run folders ---------------------------------------------------------------------------


def task_folder(task: str) -> str:
    """A task spec as a folder name: its options' ':' becomes '@' ("retrieval@start=pre_contact"),
    since Windows allows no ':' in a path (a clone with one fails there)."""
    return task.replace(":", "@")


def run_folder(out: Path, task: str, method: str, seed: int) -> Path:
    """OUT/<task>/<method>/seed<k>, the task as `task_folder` names it; a run folder written
    before that naming (the task spec's ':' kept) is still found, so it resumes."""
    d = Path(out) / task_folder(task) / method / f"seed{seed}"
    legacy = Path(out) / task / method / f"seed{seed}"
    return legacy if legacy != d and legacy.is_dir() and not d.exists() else d
