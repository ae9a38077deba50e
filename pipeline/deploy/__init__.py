"""Deployment: the asynchronous 10 Hz student loop on a simulated or real xArm + LEAP rig.

    from pipeline.deploy import DeployConfig, run_deploy
    run_deploy(DeployConfig(dry_run=True))   # newest student, real-time simulated rig, ROS 2 bag

Modules: `robot` (Robot interface, the action path, the simulated rig), `safety` (joint,
step and workspace limits), `loop` (tick scheduler, sensor buffers, the control loop),
`recorder` (rosbag2 logging, timing statistics), `replay` (open-loop replay of a recorded
episode), `hardware` (xArm, LEAP hand and RealSense adapters, not yet run on hardware),
`run` (`DeployConfig`, `run_deploy`).
"""

from __future__ import annotations

from pipeline.deploy.loop import (
    ActionSource,
    ControlLoop,
    LoopConfig,
    LoopResult,
    LoopTuning,
    PolicySource,
    SensorBuffer,
    SensorPoller,
    Tick,
    TickRecord,
    TickScheduler,
    handle_signals,
)
from pipeline.deploy.recorder import BagRecorder, read_bag, timing_stats
from pipeline.deploy.replay import RecordedEpisode, ReplaySource, load_episode
from pipeline.deploy.robot import (
    ActionConverter,
    ArmHandRobot,
    CameraTiming,
    EpisodeOutcome,
    JointDriver,
    JointState,
    Robot,
    SimRig,
    SimRigCamera,
    SimRigConfig,
)
from pipeline.deploy.run import DeployConfig, run_deploy
from pipeline.deploy.safety import SafetyConfig, SafetyLayer

__all__ = [
    "ActionConverter",
    "ActionSource",
    "ArmHandRobot",
    "BagRecorder",
    "CameraTiming",
    "ControlLoop",
    "DeployConfig",
    "EpisodeOutcome",
    "JointDriver",
    "JointState",
    "LoopConfig",
    "LoopResult",
    "LoopTuning",
    "PolicySource",
    "RecordedEpisode",
    "ReplaySource",
    "Robot",
    "SafetyConfig",
    "SafetyLayer",
    "SensorBuffer",
    "SensorPoller",
    "SimRig",
    "SimRigCamera",
    "SimRigConfig",
    "Tick",
    "TickRecord",
    "TickScheduler",
    "handle_signals",
    "load_episode",
    "read_bag",
    "run_deploy",
    "timing_stats",
]
