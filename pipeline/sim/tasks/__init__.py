"""The task registry: one name -> one Task class (each with its own default config)."""

from __future__ import annotations

from pipeline.sim.tasks.base import Task, TaskConfig
from pipeline.sim.tasks.box_push import BoxPush
from pipeline.sim.tasks.retrieval import Retrieval
from pipeline.sim.tasks.singulation import Singulation

TASKS: dict[str, type[Task]] = {t.name: t for t in (Singulation, Retrieval, BoxPush)}
DEFAULT_TASK = "singulation"


def get_task_class(name: str) -> type[Task]:
    """The registered Task class for `name`, or a ValueError listing the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        known = ", ".join(sorted(TASKS))
        raise ValueError(f"unknown task {name!r}; registered tasks: {known}") from None


def make_task(name: str, cfg: TaskConfig | None = None) -> Task:
    """Build a task by name with its default config or `cfg`."""
    return get_task_class(name)(cfg)


__all__ = ["DEFAULT_TASK", "TASKS", "Task", "TaskConfig", "get_task_class", "make_task"]
