"""Checks shared by the stages' configs: finite numbers, ranges, writable output folders."""

from __future__ import annotations

import dataclasses
import math
import tempfile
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
