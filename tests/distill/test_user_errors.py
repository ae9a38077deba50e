"""Failures a user can cause in collect and distill: one clear error before any work, nothing
left behind (no empty output folder), and corrupt or empty datasets named in the message."""

from __future__ import annotations

import shutil
import subprocess
import sys

import pytest

from pipeline.cli import main
from pipeline.distill.dataset import DatasetError, load_dataset
from pipeline.teacher.checkpoint import CheckpointError


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["collect", "--num-envs", "100000"], r"--num-envs: 100000 is outside \[1, 256\]"),
        (["collect", "--episodes", "0"], r"--episodes: 0 is outside"),
        (["collect", "--flush-every", "0"], r"--flush-every: 0 is outside"),
        (["distill", "--lr", "nan"], r"--lr: nan is not a finite number"),
        (["distill", "--val-fraction", "1.5"], r"--val-fraction: 1.5 is outside"),
        (["distill", "--batch-size", "0"], r"--batch-size: 0 is outside"),
        (["deploy", "--dry-run", "--max-sensor-age-s", "inf"], r"--max-sensor-age-s: inf is not"),
    ],
)
def test_bad_option_values_are_refused_naming_the_option(argv, message):
    with pytest.raises(ValueError, match=message):
        main(argv)


def test_an_unwritable_out_is_refused_before_any_work(teacher, tiny_dataset, tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "out"  # its parent is a file: nothing can be created there, even as root
    for argv in (
        ["collect", "--teacher", str(teacher), "--out", str(out), "--no-progress"],
        ["distill", "--dataset", str(tiny_dataset), "--out", str(out), "--no-progress"],
        ["deploy", "--dry-run", "--replay", str(tiny_dataset), "--out", str(out)],
    ):
        with pytest.raises(ValueError, match=f"--out {out} is not writable"):
            main(argv)


def test_a_failed_distill_leaves_no_empty_folder(tiny_dataset, tmp_path):
    out = tmp_path / "students" / "s"
    with pytest.raises(CheckpointError, match=r"last\.safetensors"):  # nothing to resume there
        main(["distill", "--dataset", str(tiny_dataset), "--out", str(out), "--resume",
              "--no-progress"])  # fmt: skip
    assert not (tmp_path / "students").exists()


def test_a_dataset_with_no_episodes_says_so(tmp_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path / "empty"
    feats = {"action": {"dtype": "float32", "shape": (2,), "names": None}}
    LeRobotDataset.create("local/empty", fps=10, features=feats, root=root, use_videos=False)
    with pytest.raises(DatasetError, match=f"the dataset at {root} holds no episodes"):
        load_dataset(root)


def test_a_corrupt_parquet_file_is_named(tiny_dataset, tmp_path):
    root = tmp_path / "ds"
    shutil.copytree(tiny_dataset, root)
    victim = sorted((root / "data").rglob("*.parquet"))[0]
    victim.write_bytes(victim.read_bytes()[: victim.stat().st_size // 2])  # truncated
    with pytest.raises(DatasetError, match=f"corrupt file {victim}"):
        load_dataset(root)
    res = subprocess.run(
        [sys.executable, "-m", "pipeline.cli", "distill", "--dataset", str(root), "--out",
         str(tmp_path / "s"), "--no-progress"],
        capture_output=True, text=True,
    )  # fmt: skip
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert str(victim) in res.stderr and not (tmp_path / "s").exists()
