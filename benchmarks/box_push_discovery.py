"""Box Push: how often exploration noise alone reaches the face a start must be pushed from.

Each start of Box Push is solved by pushing the box's outer face (the face away from the goal),
5 m of coherent path round the box from the ball's start. This script plays one episode on each
of N seeded copies with the PPO policy's sampling (a mean plus its noise) and counts, per start,
the share of episodes in which the ball reached the outer face (its centre beyond the face's
plane, within the face's width) and the front face. Without `--policy` the mean is zero: the
untrained policy's exploration, for white noise and for the AR(1) noise of
`--ppo.noise-correlation rho` at the same per-step scale. With `--policy CKPT` the mean is that
teacher's, and the noise is its learnt std (white and correlated): whether its exploration can
still find the start it has not solved.

    .venv/bin/python benchmarks/box_push_discovery.py
    .venv/bin/python benchmarks/box_push_discovery.py --policy RUN/last.safetensors
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.teacher.ppo import ar1_step


def discovery(num_envs: int, rho: float, policy, seed: int) -> dict[str, dict[str, float]]:
    """Per start ("-x", "+x"): share of episodes reaching the outer face, the front face, and
    success, with noise of correlation `rho` (0: white) scaled by the policy's std (1 without
    a policy)."""
    gen = torch.Generator().manual_seed(seed)
    with torch.no_grad(), BatchedSim("box_push", num_envs=num_envs, seed=seed, threads=1) as sim:
        res = sim.reset()
        half = sim.task.cfg.box_side / 2
        radius = sim.task.cfg.ball_radius
        side = torch.sign(res.explore["object_pose"][:, 0])
        finished = torch.zeros(num_envs, dtype=torch.bool)
        outer, front, success = (torch.zeros(num_envs, dtype=torch.bool) for _ in range(3))
        eps = torch.randn(num_envs, 2, generator=gen)
        for t in range(sim.cfg.episode_steps):
            if t:
                xi = torch.randn(num_envs, 2, generator=gen)
                eps = ar1_step(eps, xi, rho)  # rho 0: white
            if policy is None:
                mu, std = torch.zeros(num_envs, 2), torch.ones(num_envs, 2)
            else:
                mu, log_std, _ = policy.forward_all(res.privileged)
                std = log_std.exp()
            action = mu + std * eps
            # The ball relative to the box, with the outer side at +x for both starts.
            rel = (res.privileged[:, :2] - res.explore["object_pose"][:, :2]) * side[:, None]
            live = ~finished
            outer |= live & (rel[:, 0] > half) & (rel[:, 1].abs() < half)
            near_front = (rel[:, 1] < -half) & (rel[:, 1] > -half - 3 * radius)
            front |= live & near_front & (rel[:, 0].abs() < half)
            res = sim.step(action.clamp(-1.0, 1.0))
            success |= live & res.success
            finished |= res.terminated | res.truncated
    out = {}
    for s, name in ((-1.0, "-x"), (1.0, "+x")):
        m = side == s
        out[name] = {
            "outer_face": float(outer[m].float().mean()),
            "front_face": float(front[m].float().mean()),
            "success": float(success[m].float().mean()),
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--policy", type=Path, default=None, help="a Box Push teacher checkpoint")
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--rhos", type=float, nargs="+", default=[0.0, 0.8, 0.9, 0.95])
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--out", default="data/benchmarks/box_push_discovery.json")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = None
    if args.policy is not None:
        from pipeline.teacher.train import load_teacher

        policy, _ = load_teacher(args.policy, "box_push")
    what = f"policy {args.policy}" if policy is not None else "zero mean, std 1"
    print(f"Box Push exploration, {what}, {args.num_envs} episodes of 200 steps (seed {args.seed})")
    print(
        f"{'noise':>18} | {'-x: outer / front / success':>28} | {'+x: outer / front / success':>28}"
    )
    rows = {}
    for rho in args.rhos:
        r = discovery(args.num_envs, rho, policy, args.seed)
        rows[f"rho={rho:g}"] = r
        cells = [
            f"{r[k]['outer_face']:8.1%} / {r[k]['front_face']:6.1%} / {r[k]['success']:6.1%}"
            for k in ("-x", "+x")
        ]
        label = "white" if rho == 0 else f"AR(1) rho {rho:g}"
        print(f"{label:>18} | {cells[0]:>28} | {cells[1]:>28}")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_suffix(".tmp")
    tmp.write_text(json.dumps({"policy": str(args.policy), "rows": rows}, indent=2))
    tmp.replace(out)
    print(f"written {out}")


if __name__ == "__main__":
    main()
