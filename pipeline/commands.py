"""The `pipeline` command's subcommands, one per working stage (tyro builds the CLI from them)."""

from __future__ import annotations

from typing import Annotated

import tyro

from pipeline.deploy.run import DeployConfig
from pipeline.distill.collect import CollectConfig
from pipeline.distill.export import ExportConfig
from pipeline.distill.train import DistillConfig
from pipeline.distill.view import ViewConfig
from pipeline.sim.demo import SimDemoConfig
from pipeline.teacher.report import ReportConfig
from pipeline.teacher.sweep import SweepConfig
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


def sweep(cfg: Annotated[SweepConfig, tyro.conf.arg(name="")]) -> None:
    """A grid of teacher runs on Ray (local or a cluster); finished runs skipped, others resumed."""
    from pipeline.teacher.sweep import run_sweep

    run_sweep(cfg)


def report(cfg: Annotated[ReportConfig, tyro.conf.arg(name="")]) -> None:
    """The paper's tables (Markdown, CSV, LaTeX) and learning curves from a folder of runs."""
    from pipeline.teacher.report import run_report

    run_report(cfg)


def collect(cfg: Annotated[CollectConfig, tyro.conf.arg(name="")]) -> None:
    """Roll a trained teacher out with domain randomisation; keep successes as a LeRobot dataset."""
    from pipeline.distill.collect import run_collect

    run_collect(cfg)


def distill(cfg: Annotated[DistillConfig, tyro.conf.arg(name="")]) -> None:
    """Train the PointNet student on a collected dataset; evaluate it against its teacher."""
    from pipeline.distill.train import run_distill

    run_distill(cfg)


def view(cfg: Annotated[ViewConfig, tyro.conf.arg(name="")]) -> None:
    """Pictures of a collected episode's fused point clouds (PNG strip, GIF), target in red."""
    from pipeline.distill.view import run_view

    run_view(cfg)


def export(cfg: Annotated[ExportConfig, tyro.conf.arg(name="")]) -> None:
    """Write the student as ONNX (normalisation inside) beside its checkpoint; check both agree."""
    from pipeline.distill.export import run_export

    run_export(cfg)


def deploy(cfg: Annotated[DeployConfig, tyro.conf.arg(name="")]) -> None:
    """Run the 10 Hz control loop: the student (or --replay) on the simulated rig (--dry-run)."""
    from pipeline.deploy.run import run_deploy

    run_deploy(cfg)


def main(argv: list[str] | None = None) -> None:
    """Parse `argv` (default: sys.argv) and run the subcommand it names."""
    tyro.extras.subcommand_cli_from_dict(
        {
            "tasks": tasks,
            "sim-demo": sim_demo,
            "teacher": teacher,
            "sweep": sweep,
            "report": report,
            "collect": collect,
            "distill": distill,
            "export": export,
            "view": view,
            "deploy": deploy,
        },
        description="Sim-to-real pipeline for a LEAP hand on an xArm (ContactExplorer).",
        args=argv,
    )
