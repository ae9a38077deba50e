"""`pipeline export`: the ONNX student acts as the torch one does, and deploy runs it."""

from __future__ import annotations

import pytest
import torch

from pipeline.cli import main
from pipeline.distill.export import OnnxStudent, compare, export_onnx
from pipeline.distill.student import Student, load_student, save_student
from pipeline.teacher.checkpoint import CheckpointError


@pytest.fixture(scope="module")
def student_path(tmp_path_factory):
    torch.manual_seed(0)
    s = Student()
    # Normalisation that is not the identity, so the graph must carry it.
    s.set_normalization({
        "xyz": (torch.tensor([0.5, 0.0, 0.2]), torch.tensor([0.1, 0.2, 0.05])),
        "proprio": (torch.linspace(-1, 1, 23), torch.full((23,), 0.3)),
        "action": (torch.full((22,), 0.1), torch.full((22,), 0.5)),
    })  # fmt: skip
    path = tmp_path_factory.mktemp("students") / "student.safetensors"
    save_student(path, s, {"task": "singulation"})
    return path


def test_the_onnx_student_gives_the_torch_students_actions(student_path, tmp_path):
    student, _ = load_student(student_path)
    path = export_onnx(student, tmp_path / "s.onnx", meta={"task": "singulation"})
    onnx_student = OnnxStudent(path)
    assert onnx_student.cfg == student.cfg and onnx_student.meta["task"] == "singulation"
    report = compare(student, onnx_student, 16)
    assert report["max_abs_diff"] < 1e-5
    # The batch axis is dynamic, and one observation gives one action vector.
    pts, q = torch.randn(3, 2, 1024, 4), torch.randn(3, 2, 23)
    a, b = student.act(pts, q), onnx_student.act(pts, q)
    assert a.shape == b.shape == (3, 22) and torch.allclose(a, b, atol=1e-5)
    assert onnx_student.act(pts[0], q[0]).shape == (22,)
    assert b.abs().max() <= 1.0
    with pytest.raises(ValueError, match="student expects point clouds"):
        onnx_student.act(torch.randn(2, 512, 4), q[0])


def test_export_command_writes_beside_the_checkpoint(student_path, capsys):
    main(["export", "--student", str(student_path), "--check-samples", "8"])
    out = capsys.readouterr().out
    onnx_path = student_path.with_suffix(".onnx")
    assert onnx_path.is_file() and str(onnx_path) in out and "actions agree to" in out
    assert "onnxruntime p50" in out


def test_a_bad_onnx_file_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match="not a loadable ONNX model"):
        OnnxStudent(bad)
    with pytest.raises(CheckpointError, match="pipeline export"):
        OnnxStudent(tmp_path / "missing.onnx")


def test_deploy_runs_the_onnx_student(student_path, tmp_path, capsys):
    main(["export", "--student", str(student_path), "--check-samples", "2"])
    out = tmp_path / "run"
    main(["deploy", "--dry-run", "--student", str(student_path), "--runtime", "onnx",
          "--max-steps", "5", "--out", str(out), "--no-stop-on-success"])  # fmt: skip
    printed = capsys.readouterr().out
    assert "5 ticks" in printed and (out / "timing.json").is_file()
