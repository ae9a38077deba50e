"""Ctrl-C in `pipeline distill` keeps the last finished epoch and says how to resume."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time


def test_sigint_keeps_the_last_epoch_and_resumes(tiny_dataset, teacher, tmp_path):
    out = tmp_path / "student"
    cmd = [
        sys.executable, "-m", "pipeline.cli", "distill", "--dataset", str(tiny_dataset),
        "--teacher", str(teacher), "--out", str(out), "--epochs", "100000",
        "--eval-episodes", "0", "--no-progress",
    ]  # fmt: skip

    def epochs() -> int:
        f = out / "metrics.jsonl"
        return len(f.read_text().splitlines()) if f.exists() else 0

    def run_until(extra: list[str], n: int) -> str:
        proc = subprocess.Popen(cmd + extra, stderr=subprocess.PIPE, text=True)
        deadline = time.time() + 120
        while epochs() < n and time.time() < deadline and proc.poll() is None:
            time.sleep(0.1)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == 130, err
        assert "Traceback" not in err
        return err

    err = run_until([], 2)
    assert "resume with: pipeline distill" in err and (out / "last.safetensors").is_file()
    done = epochs()
    run_until(["--resume"], done + 2)
    recs = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["epoch"] for r in recs] == list(range(1, len(recs) + 1)) and len(recs) > done
