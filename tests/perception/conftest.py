"""Shared scenes for the perception tests: task models reset to a few seeds (built once)."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest

from pipeline.perception import default_rig, target_geom_ids
from pipeline.sim.tasks import make_task


@dataclass
class Scene:
    """A task's model with one MjData per reset seed."""

    task: str
    model: mujoco.MjModel
    datas: list[mujoco.MjData]
    target_geoms: np.ndarray


def _scene(name: str, seeds: range) -> Scene:
    task = make_task(name)
    datas = []
    for s in seeds:
        d = mujoco.MjData(task.model)
        task.reset_copy(task.model, d, np.random.default_rng(s))
        datas.append(d)
    return Scene(name, task.model, datas, target_geom_ids(task.model))


@pytest.fixture(scope="session")
def hand_scenes() -> dict[str, Scene]:
    """Singulation and retrieval, each reset with seeds 0-3."""
    return {name: _scene(name, range(4)) for name in ("singulation", "retrieval")}


@pytest.fixture(scope="session")
def rig():
    """The default two-D435 rig."""
    return default_rig()
