"""The OpenMP spin `import pipeline` sets for torch (see pipeline/__init__.py)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

PROBE = (
    "import os, pipeline; "
    "print(os.environ.get('GOMP_SPINCOUNT'), os.environ.get('OMP_WAIT_POLICY'))"
)


def _probe(env: dict[str, str], code: str = PROBE) -> subprocess.CompletedProcess:
    base = {k: v for k, v in os.environ.items() if k not in ("GOMP_SPINCOUNT", "OMP_WAIT_POLICY")}
    return subprocess.run(
        [sys.executable, "-c", code], env=base | env, capture_output=True, text=True, check=True
    )


def test_import_sets_a_short_spin():
    assert _probe({}).stdout.split() == ["10000", "None"]


@pytest.mark.parametrize("env", [{"OMP_WAIT_POLICY": "PASSIVE"}, {"GOMP_SPINCOUNT": "0"}])
def test_a_users_own_openmp_setting_wins(env):
    out = _probe(env).stdout.split()
    assert out == [env.get("GOMP_SPINCOUNT", "None"), env.get("OMP_WAIT_POLICY", "None")]


FIRST_TORCH = "import warnings; warnings.simplefilter('always'); import torch, pipeline"


def test_torch_imported_first_warns():
    assert "imported before pipeline" in _probe({}, FIRST_TORCH).stderr


def test_no_warning_when_the_user_chose_a_setting():
    assert "imported before pipeline" not in _probe({"GOMP_SPINCOUNT": "0"}, FIRST_TORCH).stderr
