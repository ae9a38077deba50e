from __future__ import annotations

import json
import subprocess
import sys

import pytest

from pipeline.cli import main


def test_tasks_lists_every_registered_task(capsys):
    main(["tasks"])
    out = capsys.readouterr().out
    for name in ("singulation", "retrieval", "box_push"):
        assert name in out
    assert "(default)" in out


def test_sim_demo_tiny_run_writes_summary(tmp_path, capsys):
    main(["sim-demo", "--steps", "3", "--num-envs", "2", "--out", str(tmp_path)])
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["task"] == "singulation" and summary["steps"] == 3
    assert summary["unstable_resets"] == 0
    out = capsys.readouterr().out
    assert "summary:" in out and str(tmp_path) in out


def test_console_script_reports_user_errors_in_one_line(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "teacher", "--task", "nope", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
    )
    assert res.returncode == 2
    assert res.stderr.strip() == (
        "pipeline: error: unknown task 'nope'; registered tasks: board_lifting, box_opening, "
        "box_push, grasping, inhand, retrieval, singulation, tiled_retrieval, waffle_opening"
    )


def test_sim_demo_rejects_an_unknown_task(tmp_path):
    with pytest.raises(ValueError, match="registered tasks"):
        main(["sim-demo", "--task", "nope", "--out", str(tmp_path)])


def test_console_script_help_lists_working_stages():
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    for stage in (
        "tasks",
        "sim-demo",
        "teacher",
        "sweep",
        "report",
        "collect",
        "distill",
        "export",
        "view",
        "deploy",
    ):
        assert stage in out, stage


def test_sigterm_while_the_modules_load_ends_in_one_line():
    """The console script catches SIGTERM before it imports torch, MuJoCo and LeRobot."""
    import signal
    import time
    from pathlib import Path

    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline.cli", "teacher", "--help"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    status = Path(f"/proc/{proc.pid}/status")
    deadline = time.time() + 30
    caught = 0
    while time.time() < deadline and proc.poll() is None:  # until SIGTERM has a handler
        line = next(x for x in status.read_text().splitlines() if x.startswith("SigCgt:"))
        caught = int(line.split()[1], 16)
        if caught & (1 << (signal.SIGTERM - 1)):
            break
        time.sleep(0.005)
    assert caught & (1 << (signal.SIGTERM - 1)), "the handler was never installed"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert err.strip() == "pipeline: SIGTERM: stopped"
