"""`pipeline deploy`: the student (or a recorded episode) at 10 Hz on the simulated or real rig.

    python -m pipeline.deploy.run --dry-run                    # newest student, simulated rig
    python -m pipeline.deploy.run --dry-run --replay data/datasets/singulation --episode 3

Writes under data/deploy/<timestamp>/: `bag/` (ROS 2 bag of everything the loop saw and sent)
and `timing.json` (tick period, latency, overruns, holds, the episode's outcome).
"""

from __future__ import annotations

import signal
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from pipeline.config import check_finite, output_folder
from pipeline.deploy.hardware import HardwareConfig, HardwareRig
from pipeline.deploy.loop import (
    ActionSource,
    ControlLoop,
    LoopConfig,
    LoopTuning,
    PolicySource,
    handle_signals,
)
from pipeline.deploy.recorder import BagRecorder, format_timing, timing_stats, write_json
from pipeline.deploy.replay import ReplaySource, load_episode
from pipeline.deploy.robot import SimRig, SimRigConfig
from pipeline.deploy.safety import SafetyConfig
from pipeline.deploy.simproc import RemoteSimRig
from pipeline.distill.student import ObservationHistory, Student, latest_student, load_student
from pipeline.interrupt import Interrupted, StopRequests
from pipeline.perception.masks import SimMask, target_geom_ids
from pipeline.perception.pointcloud import PointCloudBuilder
from pipeline.sim.tasks import DEFAULT_TASK, Task, get_task_class, make_task
from pipeline.sim.tasks.bimanual import BimanualTask
from pipeline.sim.tasks.hand_arm import HandArmTask
from pipeline.teacher.checkpoint import CheckpointError


@dataclass(frozen=True)
class DeployConfig:
    """Run the 10 Hz control loop against the simulated rig (--dry-run) or the real one."""

    dry_run: bool = False  # the simulated rig; required unless --hardware names the devices
    hardware: Path | None = None  # YAML of the real devices (see pipeline/deploy/hardware.py)
    # None: the task --student was trained on, or the one --replay's dataset was collected on,
    # else singulation
    task: str | None = None
    student: Path | None = None  # checkpoint; default: the newest student of --task
    # torch: the safetensors checkpoint; onnx: the `pipeline export` graph beside it (a
    # --student ending in .onnx implies it), run by ONNX Runtime.
    runtime: Literal["torch", "onnx"] = "torch"
    # The torch runtime's per-frame PointNet encoder: an in-memory ONNX Runtime graph of the
    # same weights (one call without the interpreter lock, about 1 ms sooner per tick on the
    # 2-core machine), or the torch module itself.
    encoder: Literal["onnx", "torch"] = "onnx"
    students_root: Path = Path("data/students")
    replay: Path | None = None  # a LeRobot dataset: send its episode's actions, not the student's
    episode: int = 0  # which episode of --replay
    duration_s: float | None = None  # s to run; default: one episode of the task
    max_steps: int | None = None  # ticks to run; default: an episode (twice a replay's length)
    max_sensor_age_s: float = 0.15  # an older newest sample makes the loop hold the robot
    stop_on_success: bool = True  # end when the simulated task reports success
    out: Path | None = None  # default: data/deploy/<timestamp>
    record: bool = True  # write the ROS 2 bag
    record_frames: bool = False  # also the depth frames used (about 1.5 MB/s)
    sim: SimRigConfig = field(default_factory=SimRigConfig)
    safety: SafetyConfig = field(default_factory=SafetyConfig)
    tuning: LoopTuning = field(default_factory=LoopTuning)

    def __post_init__(self) -> None:
        check_finite(self)
        if not self.dry_run and self.hardware is None:
            raise ValueError(
                "no robot to run on: pass --dry-run for the simulated rig, or --hardware FILE "
                "naming the xArm, LEAP hand and RealSense devices"
            )
        if self.dry_run and self.hardware is not None:
            raise ValueError("--dry-run and --hardware exclude each other: pick one")
        if self.replay is not None and not self.dry_run:
            raise ValueError(
                "--replay restarts an episode from its recorded simulator state: it needs --dry-run"
            )
        if self.duration_s is not None and not self.duration_s > 0:
            raise ValueError(f"--duration-s must be > 0, got {self.duration_s}")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"--max-steps must be >= 1, got {self.max_steps}")
        if not self.max_sensor_age_s > 0:
            raise ValueError(f"--max-sensor-age-s must be > 0, got {self.max_sensor_age_s}")
        if self.episode < 0:
            raise ValueError(f"--episode must be >= 0, got {self.episode}")

    def out_dir(self) -> Path:
        """The run's folder (a fresh timestamped one by default)."""
        if self.out is not None:
            return Path(self.out)
        root = Path("data/deploy") / time.strftime("%Y%m%d-%H%M%S")
        path, k = root, 1
        while path.exists():
            path, k = root.with_name(f"{root.name}-{k}"), k + 1
        return path


def _implied_task(cfg: DeployConfig) -> str:
    """The task a --student or --replay names (read from its metadata), else the default."""
    import json

    from pipeline.distill.dataset import STATE_FILE
    from pipeline.teacher.checkpoint import load_checkpoint

    if cfg.replay is not None:
        state = Path(cfg.replay) / STATE_FILE
        try:
            return str(json.loads(state.read_text()).get("task", DEFAULT_TASK))
        except (OSError, ValueError):
            return DEFAULT_TASK  # not ours, or unreadable: load_episode says what is wrong
    if cfg.student is not None:
        path = Path(cfg.student)
        if cfg.runtime == "onnx" or path.suffix == ".onnx":
            path = path.with_suffix(".safetensors")
        if path.is_file():
            return str(load_checkpoint(path)[1].get("task", DEFAULT_TASK))
    return DEFAULT_TASK


def _student_source(cfg: DeployConfig, task: Task) -> tuple[PolicySource, Path, int]:
    path = (
        Path(cfg.student)
        if cfg.student is not None
        else latest_student(task.name, cfg.students_root)
    )
    if cfg.runtime == "onnx" or path.suffix == ".onnx":
        from pipeline.distill.export import OnnxStudent

        path = path.with_suffix(".onnx")
        student: Student | OnnxStudent = OnnxStudent(path, threads=cfg.tuning.torch_threads)
        meta = student.meta
    else:
        student, meta = load_student(path)
    if meta.get("task", task.name) != task.name:
        raise CheckpointError(
            f"{path} is a student for {meta['task']!r}, not {task.name!r}; pass --task "
            f"{meta['task']} or another --student"
        )
    c = student.cfg
    if c.proprio_dim != task.proprio_dim or c.action_dim != task.action_dim:
        raise CheckpointError(
            f"{path} maps {c.proprio_dim} joints to {c.action_dim} actions; the xArm + LEAP rig "
            f"on {task.name!r} needs {task.proprio_dim} -> {task.action_dim}"
        )
    return _policy(student, cfg), path, c.history


def _policy(student: Any, cfg: DeployConfig) -> PolicySource:
    return PolicySource(student, encoder=cfg.encoder, threads=cfg.tuning.torch_threads)


def run_deploy(
    cfg: DeployConfig, task: Task | None = None, student: Student | None = None
) -> dict[str, Any]:
    """Run the loop; prints a one-line summary and the output paths, returns the summary.

    `task` overrides --task with a configured Task (tests use this); `student` overrides
    --student with a model in memory.
    """
    # A signal before the loop runs (loading, connecting) stops it at its first tick, so even
    # an early Ctrl-C or SIGTERM ends with the robot held, a closed bag and timing.json.
    with StopRequests(
        "stopping once the loop has started: it holds the robot, closes the bag"
    ) as early:
        return _deploy(cfg, task, student, early)


def _deploy(
    cfg: DeployConfig, task: Task | None, student: Student | None, early: StopRequests
) -> dict[str, Any]:
    # Phase: task and action source.
    if task is None:
        name = cfg.task or _implied_task(cfg)
        get_task_class(name)
        task = make_task(name)
    if not isinstance(task, HandArmTask | BimanualTask):
        raise ValueError(
            f"deploy drives the xArm + LEAP hand; task {task.name!r} has no such robot"
        )
    source: ActionSource
    episode = None
    student_path: Path | None = None
    history = 2
    if cfg.replay is not None:
        episode = load_episode(cfg.replay, cfg.episode)
        source = ReplaySource(episode)
    elif student is not None:
        source, history = _policy(student, cfg), student.cfg.history
    else:
        source, student_path, history = _student_source(cfg, task)
    episode_ticks = len(episode) if episode is not None else task.cfg.episode_steps
    max_steps = cfg.max_steps
    if max_steps is None and cfg.duration_s is None:
        # A replay ends itself after its last action; held ticks (stale joint readings) do not
        # consume actions, so its cap leaves room for them.
        max_steps = episode_ticks if episode is None else 2 * episode_ticks
    loop_cfg = LoopConfig(
        rate_hz=task.cfg.control_hz,
        max_sensor_age_s=cfg.max_sensor_age_s,
        max_steps=max_steps,
        duration_s=cfg.duration_s,
        stop_on_success=cfg.stop_on_success and episode is None,
        tuning=cfg.tuning,
    )
    # The hardware file is checked before any folder is made or device touched.
    hardware = None if cfg.hardware is None else HardwareConfig.from_yaml(cfg.hardware)
    if hardware is not None and isinstance(task, BimanualTask) and hardware.left is None:
        raise ValueError(
            f"{task.name!r} needs two robots: describe the left one under 'left' (its 'xarm' "
            f"and 'hand') in {cfg.hardware}"
        )
    out = cfg.out_dir()
    with output_folder(out):  # checked writable first; removed again if the run fails empty
        result, recorder, replay, loop_cfg, bag, stop_signal = _run_loop(
            cfg, task, episode, source, history, loop_cfg, out, early, hardware
        )
    return _report(
        cfg, task, episode, student_path, result, recorder, replay, loop_cfg, bag, out, stop_signal
    )


def _run_loop(cfg, task, episode, source, history, loop_cfg, out, early, hardware):
    """The rig, the loop, the run (the signals of `early` that came before it stop it at once)."""
    if cfg.dry_run:
        rig: SimRig | RemoteSimRig | HardwareRig = (
            RemoteSimRig(task, cfg.sim, cfg.safety, realtime_priority=cfg.tuning.realtime_priority)
            if cfg.sim.separate_process
            else SimRig(task, cfg.sim, cfg.safety)
        )
    else:
        assert hardware is not None
        rig = HardwareRig(hardware, task, cfg.safety)
    simulated = not isinstance(rig, HardwareRig)
    bag = out / "bag"
    with rig:
        if episode is not None:
            assert not isinstance(rig, HardwareRig)
            rig.prepare_replay(episode)
        mask = SimMask(target_geom_ids(rig.model)) if simulated else rig.mask
        recorder = (
            BagRecorder(
                bag, rig.robot.joint_names, [c.calibration for c in rig.cameras], cfg.record_frames
            )
            if cfg.record
            else None
        )
        loop = ControlLoop(
            loop_cfg,
            rig.robot,
            rig.cameras,
            source,
            PointCloudBuilder(rig.calibration),
            mask,
            ObservationHistory(history),
            recorder,
            status=None if isinstance(rig, HardwareRig) else rig.outcome,
        )
        with handle_signals(loop):
            if early.signum is not None:
                loop.stop_signal = early.signum
                loop.request_stop(f"signal {early.name}")
            result = loop.run()
        replay = (
            rig.replay_report(episode)
            if episode is not None and not isinstance(rig, HardwareRig)
            else None
        )
    return result, recorder, replay, loop_cfg, bag, loop.stop_signal


def _report(cfg, task, episode, student_path, result, recorder, replay, loop_cfg, bag, out, sig):
    """Write timing.json, print the summary and the paths; a signal exits 128 + its number."""
    stats = timing_stats(result.records, loop_cfg.rate_hz)
    # Clouds the polling thread built ahead, per tick (what the prebuild costs beside the ticks).
    stats["prebuilds_per_tick"] = result.prebuilds / max(1, len(result.records))
    outcome = None if result.outcome is None else asdict(result.outcome)
    summary: dict[str, Any] = {
        "task": task.name,
        "mode": ("replay" if episode is not None else "student")
        + (" dry run" if cfg.dry_run else ""),
        "student": None if student_path is None else str(student_path),
        "stop_reason": result.stop_reason,
        "outcome": outcome,
        "timing": stats,
        "replay": replay,
        "sensor_errors": result.sensor_errors,
        "holds": [{"tick": r.index, "reason": r.hold_reason} for r in result.holds][:100],
        "bag": str(bag) if cfg.record else None,
        "bag_messages": dict(recorder.counts) if recorder is not None else {},
        "clock_offset_s": recorder.clock_offset_s if recorder is not None else None,
    }
    timing_path = write_json(out / "timing.json", summary)
    summary["timing_json"] = str(timing_path)
    success = "n/a" if outcome is None else ("yes" if outcome["success"] else "no")
    print(
        f"deploy {task.name} {summary['mode']}: {stats['ticks']} ticks, {stats['sent']} sent in "
        f"{stats['span_s']:.1f} s, success {success} ({result.stop_reason}); {format_timing(stats)}"
    )
    if replay is not None:
        mm = {k: replay[k] * 1e3 for k in ("final_position_error_m", "max_position_error_m")}
        print(
            f"  replay   episode {replay['episode']}: final object pose off by "
            f"{mm['final_position_error_m']:.2f} mm / {replay['final_angle_error_deg']:.2f} deg "
            f"after {replay['steps']} steps (max {mm['max_position_error_m']:.2f} mm; object "
            f"moved {replay['object_moved_m'] * 1e3:.1f} mm)"
        )
        if replay["commands_off_schedule"]:
            print(
                f"  replay   {replay['commands_off_schedule']} command(s) landed off their control "
                f"boundary (by up to {replay['max_command_offset_ms']:.0f} ms): the loop was late, "
                "so the replay cannot match the recording exactly"
            )
    if cfg.record:
        print(f"  bag      {bag}")
    print(f"  timing   {timing_path}")
    if sig is not None:
        name = signal.Signals(sig).name
        raise Interrupted(sig, f"{name}: deploy stopped after {stats['ticks']} ticks, robot held")
    return summary


def main(argv: list[str] | None = None) -> None:
    """`python -m pipeline.deploy.run` until the CLI has a deploy subcommand."""
    import tyro

    run_deploy(tyro.cli(DeployConfig, args=argv))


if __name__ == "__main__":
    main()
