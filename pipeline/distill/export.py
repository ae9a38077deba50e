"""`pipeline export`: the student as an ONNX graph, and an ONNX Runtime student for deploy.

The graph takes raw observations and returns actions in [-1, 1]: the dataset normalisation,
the PointNet, the head, the action de-normalisation and the clamp are all inside it, so a rig
needs nothing of this package to run it (ONNX Runtime, TensorRT, or any other runtime):

    inputs   points  float32 (B, H, P, 4)   fused masked cloud history, oldest first
             proprio float32 (B, H, J)      joint position history
    output   action  float32 (B, A)         in [-1, 1]

The student's config and metadata ride along as the model's metadata (`pipeline.config`,
`pipeline.meta`, JSON), so `OnnxStudent` rebuilds the same interface as `Student` from the
file alone. The batch axis is dynamic; H, P, J and A are fixed by the config.
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from pipeline.distill.student import Student, StudentConfig, latest_student, load_student
from pipeline.teacher.checkpoint import CheckpointError

OPSET = 17


class _Graph(nn.Module):
    """A pure function of the student and batched tensors (what an ONNX graph records)."""

    def __init__(self, student: Student, fn: Any):
        super().__init__()
        self.student, self.fn = student, fn

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.fn(self.student, *inputs)


def _act(s: Student, points: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    return s.denormalize(s(points, proprio)).clamp(-1.0, 1.0)


def _encode(s: Student, cloud: torch.Tensor) -> torch.Tensor:
    return s.encode(cloud)


def _head(s: Student, features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
    return s.denormalize(s.decide(features, proprio)).clamp(-1.0, 1.0)


def export_onnx(student: Student, path: Path, meta: dict[str, Any] | None = None) -> Path:
    """Write `student` as ONNX at `path` (atomically: a temporary file, then one rename)."""
    import onnx

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    c = student.cfg
    points = torch.zeros(1, c.history, c.num_points, 4)
    proprio = torch.zeros(1, c.history, c.proprio_dim)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        graph = _Graph(student.eval(), _act)
        with torch.no_grad(), warnings.catch_warnings():
            # The shape check in Student.forward is a constant of the traced graph: fine,
            # since the graph's input shapes are fixed but for the batch.
            warnings.simplefilter("ignore", torch.jit.TracerWarning)
            torch.onnx.export(
                graph, (points, proprio), tmp, input_names=["points", "proprio"],
                output_names=["action"], opset_version=OPSET, dynamo=False,
                dynamic_axes={"points": {0: "batch"}, "proprio": {0: "batch"},
                              "action": {0: "batch"}},
            )  # fmt: skip
        model = onnx.load(tmp)
        onnx.checker.check_model(model)
        props = {
            "pipeline.config": json.dumps(dataclasses.asdict(c)),
            "pipeline.meta": json.dumps(meta or {}),
        }
        for k, v in props.items():
            entry = model.metadata_props.add()
            entry.key, entry.value = k, v
        onnx.save(model, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


class OnnxStudent:
    """A student run by ONNX Runtime, with `Student`'s `cfg` and `act` (torch in, torch out)."""

    def __init__(self, path: Path, threads: int = 1):
        import onnxruntime as ort

        path = Path(path)
        if not path.is_file():
            raise CheckpointError(f"no ONNX student at {path}; write one with `pipeline export`")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)  # the loop's own threads need the cores
        opts.inter_op_num_threads = 1
        try:
            self.session = ort.InferenceSession(
                str(path), sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # onnxruntime raises its own kinds on a bad file
            cause = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise CheckpointError(f"{path} is not a loadable ONNX model: {cause}") from e
        props = self.session.get_modelmeta().custom_metadata_map
        if "pipeline.config" not in props:
            raise CheckpointError(f"{path} is not a student exported by `pipeline export`")
        cfg = json.loads(props["pipeline.config"])
        self.cfg = StudentConfig(
            **{k: tuple(v) if isinstance(v, list) else v for k, v in cfg.items()}
        )
        self.meta = json.loads(props.get("pipeline.meta", "{}"))
        self.path = path

    def eval(self) -> OnnxStudent:  # the deploy loop's PolicySource calls this
        return self

    def act(self, points: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """Actions in [-1, 1]: (B, A) for batched inputs, (A,) for one observation."""
        p = np.asarray(points, dtype=np.float32)
        q = np.asarray(proprio, dtype=np.float32)
        single = p.ndim == 3
        if single:
            p, q = p[None], q[None]
        c = self.cfg
        if p.shape[1:] != (c.history, c.num_points, 4) or q.shape[1:] != (c.history, c.proprio_dim):
            raise ValueError(
                f"student expects point clouds (..., {(c.history, c.num_points, 4)}) and proprio "
                f"(..., {(c.history, c.proprio_dim)}); got {p.shape} and {q.shape}"
            )
        (out,) = self.session.run(["action"], {"points": p, "proprio": q})
        t = torch.from_numpy(out)
        return t[0] if single else t


class OnnxStudentParts:
    """A student's two deploy-time steps as ONNX Runtime sessions built in memory: the
    per-frame PointNet encoder (normalisation inside; (P, 4) cloud -> (D,) features) and the
    head ((H, D) features + (H, J) proprio -> (A,) action in [-1, 1]).

    The deploy loop encodes one new frame per tick and keeps the older frame's features
    (`PolicySource`); torch runs the two as a few dozen calls, each taking the interpreter lock
    back from the loop's other threads, ONNX Runtime as two calls without it (the encoder alone:
    1.25-2.2 against 2.0-4.4 ms per frame on one core of the 2-core machine, warm to cold).
    Built from the torch module (nothing written to disk) and checked against it on a random
    observation: `ValueError` if they differ by more than `tol`.
    """

    def __init__(self, student: Student, threads: int = 1, tol: float = 1e-4):
        import onnxruntime as ort

        student = student.eval()
        c = student.cfg
        gen = torch.Generator().manual_seed(0)
        cloud = torch.rand(1, c.num_points, 4, generator=gen)
        cloud[..., :3] = cloud[..., :3] * 0.6 + torch.tensor([0.3, -0.3, 0.05])
        with torch.no_grad():
            feats = student.encode(cloud).expand(1, c.history, -1).contiguous()
        proprio = torch.rand(1, c.history, c.proprio_dim, generator=gen) - 0.5
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = max(1, threads)
        opts.inter_op_num_threads = 1

        def session(graph: nn.Module, inputs: tuple, names: list[str], out: str):
            import io

            buf = io.BytesIO()
            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore")  # the tracer's notes on constant shapes
                torch.onnx.export(
                    graph, inputs, buf, input_names=names, output_names=[out],
                    opset_version=OPSET, dynamo=False,
                )  # fmt: skip
            return ort.InferenceSession(
                buf.getvalue(), sess_options=opts, providers=["CPUExecutionProvider"]
            )

        self._encoder = session(_Graph(student, _encode), (cloud,), ["cloud"], "features")
        self._head = session(
            _Graph(student, _head), (feats, proprio), ["features", "proprio"], "action"
        )
        self.cfg = c
        with torch.no_grad():
            want_f = student.encode(cloud)[0]
            want_a = student.act_from_features(feats[0], proprio[0])
        err = max(
            float((self.encode(cloud[0]) - want_f).abs().max()),
            float((self.act_from_features(feats[0], proprio[0]) - want_a).abs().max()),
        )
        if not err <= tol:
            raise ValueError(f"the ONNX student parts are {err:.2e} off torch's (tol {tol:g})")

    def encode(self, cloud: torch.Tensor) -> torch.Tensor:
        """(P, 4) raw cloud -> (D,) features."""
        p = np.asarray(cloud, dtype=np.float32)
        if p.shape != (self.cfg.num_points, 4):
            raise ValueError(f"encoder expects a ({self.cfg.num_points}, 4) cloud, got {p.shape}")
        (out,) = self._encoder.run(["features"], {"cloud": p[None]})
        return torch.from_numpy(out[0])

    def act_from_features(self, features: torch.Tensor, proprio: torch.Tensor) -> torch.Tensor:
        """(H, D) features and (H, J) raw proprio -> (A,) action in [-1, 1]."""
        f = np.asarray(features, dtype=np.float32)[None]
        q = np.asarray(proprio, dtype=np.float32)[None]
        (out,) = self._head.run(["action"], {"features": f, "proprio": q})
        return torch.from_numpy(out[0])


# ----- the command ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ExportConfig:
    """Export a student to ONNX next to its safetensors and check both agree."""

    student: Path | None = None  # checkpoint; default: the newest student of --task
    task: str = "singulation"
    students_root: Path = Path("data/students")
    out: Path | None = None  # default: the checkpoint's path with .onnx
    check_samples: int = 64  # observations both runtimes act on (agreement and timing)
    tolerance: float = 1e-4  # largest |action difference| accepted between the two


def compare(student: Student, onnx_student: OnnxStudent, n: int, seed: int = 0) -> dict:
    """Act with both on the same `n` single observations (cloud statistics around the
    student's own normalisation, so the inputs look like its data): the largest action
    difference and each runtime's per-call latency (p50 / p99, ms)."""
    c = student.cfg
    gen = torch.Generator().manual_seed(seed)
    std, mean = student.xyz_std, student.xyz_mean
    worst, times = 0.0, {"torch": [], "onnx": []}
    for _ in range(n):
        xyz = torch.randn(c.history, c.num_points, 3, generator=gen) * std + mean
        mask = (torch.rand(c.history, c.num_points, 1, generator=gen) < 0.2).float()
        pts = torch.cat([xyz, mask], -1)
        q = torch.randn(c.history, c.proprio_dim, generator=gen) * student.proprio_std
        q = q + student.proprio_mean
        t0 = time.perf_counter()
        a = student.act(pts, q)
        t1 = time.perf_counter()
        b = onnx_student.act(pts, q)
        t2 = time.perf_counter()
        times["torch"].append(t1 - t0)
        times["onnx"].append(t2 - t1)
        worst = max(worst, float((a - b).abs().max()))
    out: dict[str, Any] = {"samples": n, "max_abs_diff": worst}
    for k, v in times.items():
        ms = np.asarray(v[1:] or v) * 1e3  # the first call warms up
        out[f"{k}_ms_p50"] = float(np.percentile(ms, 50))
        out[f"{k}_ms_p99"] = float(np.percentile(ms, 99))
    return out


def run_export(cfg: ExportConfig) -> dict[str, Any]:
    """Export, reload with ONNX Runtime, compare; prints a one-line summary and the path."""
    if cfg.check_samples < 1:
        raise ValueError(f"--check-samples must be >= 1, got {cfg.check_samples}")
    if not cfg.tolerance > 0:
        raise ValueError(f"--tolerance must be > 0, got {cfg.tolerance}")
    src = (
        Path(cfg.student)
        if cfg.student is not None
        else latest_student(cfg.task, cfg.students_root)
    )
    student, meta = load_student(src)
    torch.set_num_threads(1)
    dst = Path(cfg.out) if cfg.out is not None else src.with_suffix(".onnx")
    export_onnx(student, dst, meta={**meta, "source": str(src)})
    report = compare(student, OnnxStudent(dst), cfg.check_samples)
    if report["max_abs_diff"] > cfg.tolerance:
        dst.unlink()
        raise ValueError(
            f"the ONNX student differs from {src} by {report['max_abs_diff']:.2e} "
            f"(> --tolerance {cfg.tolerance:g}); nothing written"
        )
    print(
        f"export: {src.name} -> ONNX (opset {OPSET}); actions agree to "
        f"{report['max_abs_diff']:.1e} on {report['samples']} observations; one observation: "
        f"torch p50 {report['torch_ms_p50']:.2f} / p99 {report['torch_ms_p99']:.2f} ms, "
        f"onnxruntime p50 {report['onnx_ms_p50']:.2f} / p99 {report['onnx_ms_p99']:.2f} ms"
    )
    print(f"  onnx     {dst}")
    return {**report, "onnx": str(dst), "student": str(src)}
