"""The task registry: one name -> one Task class (each with its own default config).

A task is named by a spec, `name` or `name:key=value,key=value`: the options override scalar
fields of the task's default config (`retrieval:start=pre_contact` is retrieval from the
hand-designed pre-contact start). Every stage takes such a spec where it takes a task name, and
a run's folder and checkpoint carry it, so collection and evaluation rebuild the same task.
"""

from __future__ import annotations

import dataclasses

from pipeline.sim.tasks.base import Task, TaskConfig
from pipeline.sim.tasks.bimanual import BoardLifting, BoxOpening, WaffleOpening
from pipeline.sim.tasks.box_push import BoxPush
from pipeline.sim.tasks.grasping import Grasping
from pipeline.sim.tasks.inhand import InHandReorientation
from pipeline.sim.tasks.retrieval import Retrieval
from pipeline.sim.tasks.singulation import Singulation
from pipeline.sim.tasks.tiled_retrieval import TiledRetrieval

TASKS: dict[str, type[Task]] = {
    t.name: t
    for t in (
        Singulation,
        Retrieval,
        BoxPush,
        TiledRetrieval,
        Grasping,
        InHandReorientation,
        BoardLifting,
        BoxOpening,
        WaffleOpening,
    )
}
DEFAULT_TASK = "singulation"


def parse_task(spec: str) -> tuple[str, dict[str, str]]:
    """'name:key=value,...' -> (name, {key: value}); a plain name has no options."""
    name, _, rest = spec.partition(":")
    options = {}
    for item in filter(None, rest.split(",")):
        key, eq, value = item.partition("=")
        if not eq or not key:
            raise ValueError(f"task option {item!r} in {spec!r} is not key=value")
        options[key.strip()] = value.strip()
    return name, options


def _convert(value: str, default, key: str, spec: str):
    if isinstance(default, bool):
        if value.lower() in ("1", "true", "yes", "on"):
            return True
        if value.lower() in ("0", "false", "no", "off"):
            return False
    elif isinstance(default, int | float | str):
        try:
            return type(default)(value)
        except ValueError:
            pass
    else:
        raise ValueError(f"task option {key!r} in {spec!r} cannot be set from a task name")
    raise ValueError(f"task option {key}={value!r} in {spec!r} is not a {type(default).__name__}")


def task_config(spec: str) -> TaskConfig:
    """The config a task spec names: the task's defaults with its options applied."""
    name, options = parse_task(spec)
    cls = get_task_class(name)
    cfg = cls.Config()
    if not options:
        return cfg
    fields = {f.name for f in dataclasses.fields(cfg)}
    unknown = sorted(set(options) - fields)
    if unknown:
        raise ValueError(
            f"task {name!r} has no option {', '.join(map(repr, unknown))}; its options: "
            + ", ".join(sorted(fields))
        )
    values = {k: _convert(v, getattr(cfg, k), k, spec) for k, v in options.items()}
    return dataclasses.replace(cfg, **values)


def get_task_class(spec: str) -> type[Task]:
    """The registered Task class for a spec, or a ValueError naming the known tasks/options."""
    name, options = parse_task(spec)
    try:
        cls = TASKS[name]
    except KeyError:
        known = ", ".join(sorted(TASKS))
        raise ValueError(f"unknown task {name!r}; registered tasks: {known}") from None
    if options:
        task_config(spec)  # checks the options (names, types, the config's own checks)
    return cls


def make_task(spec: str, cfg: TaskConfig | None = None) -> Task:
    """Build a task from its spec with the spec's config, or with `cfg`."""
    cls = get_task_class(spec)
    return cls(cfg if cfg is not None else task_config(spec))


__all__ = [
    "DEFAULT_TASK",
    "TASKS",
    "Task",
    "TaskConfig",
    "get_task_class",
    "make_task",
    "parse_task",
    "task_config",
]
