"""Shared fixtures: a barely trained singulation teacher and a tiny dataset collected with it."""

import pytest

from pipeline.distill.collect import CollectConfig, run_collect
from pipeline.sim.tasks.singulation import Singulation, SingulationConfig
from pipeline.teacher.ppo import PPOConfig
from pipeline.teacher.train import TeacherConfig, TeacherRun


def easy(**kw) -> Singulation:
    """Singulation where every episode succeeds after a few steps (no contact needed)."""
    base = dict(success_threshold=10.0, success_needs_contact=False, success_hold_steps=2)
    return Singulation(SingulationConfig(**{**base, **kw}))


@pytest.fixture(scope="session")
def teacher(tmp_path_factory):
    """A (barely trained) singulation teacher checkpoint."""
    out = tmp_path_factory.mktemp("teachers")
    cfg = TeacherConfig(
        task="singulation", num_envs=2, total_steps=32, eval_envs=1, threads=1, out=out,
        progress=False, ppo=PPOConfig(hidden=(32, 32), epochs=1, minibatches=1),
    )  # fmt: skip
    TeacherRun(cfg).run()
    return cfg.run_dir() / "last.safetensors"


@pytest.fixture(scope="session")
def tiny_dataset(teacher, tmp_path_factory):
    """Four successful episodes of five frames each."""
    out = tmp_path_factory.mktemp("datasets") / "singulation"
    cfg = CollectConfig(
        teacher=teacher, task="singulation", num_envs=2, threads=1, out=out, progress=False,
        episodes=4, flush_every=4,
    )  # fmt: skip
    run_collect(cfg, task=easy(success_hold_steps=5))
    return out
