"""The `pipeline` command: one subcommand per working stage."""

from __future__ import annotations

from typing import Annotated

import tyro

from pipeline.deploy.run import DeployConfig
from pipeline.distill.collect import CollectConfig
from pipeline.distill.train import DistillConfig
from pipeline.sim.demo import SimDemoConfig
from pipeline.teacher.train import TeacherConfig


def tasks() -> None:
    """List the registered tasks with a one-line description each."""
    from pipeline.sim.tasks import DEFAULT_TASK, TASKS

    width = max(len(n) for n in TASKS)
    for name, cls in TASKS.items():
        mark = " (default)" if name == DEFAULT_TASK else ""
        print(f"{name:<{width}}  {cls.description}{mark}")


def sim_demo(cfg: Annotated[SimDemoConfig, tyro.conf.arg(name="")]) -> None:
    """Roll out the default task briefly; save a picture of the scene and a summary."""
    from pipeline.sim.demo import run_sim_demo

    run_sim_demo(cfg)


def teacher(cfg: Annotated[TeacherConfig, tyro.conf.arg(name="")]) -> None:
    """Train a privileged-state PPO teacher with the ContactExplorer bonus (or a baseline)."""
    from pipeline.teacher.train import run_teacher

    run_teacher(cfg)


def collect(cfg: Annotated[CollectConfig, tyro.conf.arg(name="")]) -> None:
    """Roll a trained teacher out with domain randomisation; keep successes as a LeRobot dataset."""
    from pipeline.distill.collect import run_collect

    run_collect(cfg)


def distill(cfg: Annotated[DistillConfig, tyro.conf.arg(name="")]) -> None:
    """Train the PointNet student on a collected dataset; evaluate it against its teacher."""
    from pipeline.distill.train import run_distill

    run_distill(cfg)


def deploy(cfg: Annotated[DeployConfig, tyro.conf.arg(name="")]) -> None:
    """Run the 10 Hz control loop: the student (or --replay) on the simulated rig (--dry-run)."""
    from pipeline.deploy.run import run_deploy

    run_deploy(cfg)


def main(argv: list[str] | None = None) -> None:
    """Entry point of the console script."""
    tyro.extras.subcommand_cli_from_dict(
        {
            "tasks": tasks,
            "sim-demo": sim_demo,
            "teacher": teacher,
            "collect": collect,
            "distill": distill,
            "deploy": deploy,
        },
        description="Sim-to-real pipeline for a LEAP hand on an xArm (ContactExplorer).",
        args=argv,
    )


def entry() -> None:
    """The console script: user errors (bad names, missing or corrupt files, a used output
    folder) end with one line on stderr and exit status 2, not a traceback. Set
    PIPELINE_DEBUG=1 for the traceback."""
    import os
    import sys

    from pipeline.distill.dataset import DatasetError
    from pipeline.interrupt import Interrupted
    from pipeline.teacher.checkpoint import CheckpointError

    try:
        main()
    except Interrupted as e:  # a long run stopped by a signal, its state saved
        print(f"pipeline: {e}", file=sys.stderr)
        sys.exit(e.exit_code)
    except KeyboardInterrupt:  # a second Ctrl-C, or one outside a resumable loop
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        print("pipeline: interrupted", file=sys.stderr)
        sys.exit(130)
    except (ValueError, FileExistsError, FileNotFoundError, CheckpointError, DatasetError) as e:
        if os.environ.get("PIPELINE_DEBUG"):
            raise
        print(f"pipeline: error: {e}", file=sys.stderr)
        sys.exit(2)


if __name__ == "__main__":
    entry()
