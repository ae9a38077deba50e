"""Student speed: behaviour-cloning training samples/s at the default batch size (2 threads),
and single-observation inference latency p50 / p99 on one thread (target p99 <= 5 ms).

Synthetic inputs of the real shapes (2 x 1024 x 4 points, 2 x 23 joints); the data loader
is not included (it is measured end to end by `pipeline distill`'s own samples/s).
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from pipeline.distill.student import Student
from pipeline.distill.train import DistillConfig, augment


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, default=8)
    ap.add_argument("--inferences", type=int, default=300)
    ap.add_argument("--out", default="data/benchmarks/student_speed.json")
    args = ap.parse_args()
    cfg = DistillConfig()
    torch.manual_seed(0)
    model = Student()
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr)
    b = cfg.batch_size
    pts, q, act = torch.rand(b, 2, 1024, 4), torch.rand(b, 2, 23), torch.rand(b, 22)
    gen = torch.Generator().manual_seed(0)
    torch.set_num_threads(2)
    times = []
    for k in range(args.batches + 1):
        t0 = time.perf_counter()
        loss = (model(augment(pts, cfg, gen), q) - act).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if k:
            times.append(time.perf_counter() - t0)
    train = b / float(np.median(times))
    torch.set_num_threads(1)
    model.eval()
    x, y = torch.rand(2, 1024, 4), torch.rand(2, 23)
    lat = []
    for k in range(args.inferences + 10):
        t0 = time.perf_counter()
        model.act(x, y)
        if k >= 10:
            lat.append(time.perf_counter() - t0)
    p50, p99 = (float(np.percentile(lat, p)) * 1e3 for p in (50, 99))
    print(f"training  batch {b}: {train:.0f} samples/s (2 threads, augmentation included)")
    print(f"inference one observation: p50 {p50:.2f} ms  p99 {p99:.2f} ms (1 thread; target 5)")
    res = {"batch_size": b, "train_samples_per_s": train, "infer_p50_ms": p50, "infer_p99_ms": p99}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
