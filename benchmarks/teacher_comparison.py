"""Teacher methods compared at one budget: success figures, wall-clock, learning curves.

Defaults reproduce the paper's object-state diagnostic: Box Push, `contact_explorer`
against the `single_state` ablation, 3 seeds each (paper: 100% against 18%). Fresh seeds of one
method, solved runs stopping early (one invocation per core, then `--report-only`):
    python benchmarks/teacher_comparison.py --methods contact_explorer --seeds 40 41 42 \
        --threads 1 --stop-success 0.95 --out data/benchmarks/fresh
The same script runs the Retrieval comparison:
    python benchmarks/teacher_comparison.py --task retrieval --methods contact_explorer tr \
        --seeds 0 --total-steps 3000000
Each run is a normal `pipeline teacher` run under --out (resumable); a finished run is
read back instead of trained again, so two invocations with --threads 1 and different
--methods can share a 2-core machine and a third one prints the table. With --report-only it
trains nothing: unfinished runs (still training elsewhere, or killed) are listed and left out,
and the table and plot of such a partial report get a `_partial` suffix.
Prints one line per run and the mean per method, and writes an overlay of the evaluation
curves as PNG.
"""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets the OpenMP spin before torch loads it)
import argparse
import json
import statistics
from pathlib import Path

import torch

from pipeline.sim.batch import BatchedSim
from pipeline.teacher.explorer import ContactExplorerConfig
from pipeline.teacher.train import TeacherConfig, TeacherRun, load_teacher


@torch.no_grad()
def box_push_success_by_start(policy: Path, episodes: int = 64, seed: int = 20_000):
    """Deterministic success of a Box Push policy from the -x and from the +x start.

    The diagnostic's point is whether a method solves both starts; the overall rate cannot
    tell one side solved (50%) from both half solved.
    """
    model, _ = load_teacher(policy, "box_push")
    with BatchedSim("box_push", num_envs=episodes, seed=seed, threads=1) as sim:
        res = sim.reset()
        side = res.explore["object_pose"][:, 0] > 0
        finished = torch.zeros(episodes, dtype=torch.bool)
        success = torch.zeros(episodes, dtype=torch.bool)
        for _ in range(sim.cfg.episode_steps + 1):
            res = sim.step(model.act(res.privileged, deterministic=True))
            success |= res.success & ~finished
            finished |= res.terminated | res.truncated
            if finished.all():
                break
    return float(success[~side].float().mean()), float(success[side].float().mean())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="box_push")
    ap.add_argument("--methods", nargs="+", default=["contact_explorer", "single_state"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--total-steps", type=int, default=3_000_000)
    ap.add_argument("--num-envs", type=int, default=256)  # Box Push learns far better than at 64
    ap.add_argument("--threads", type=int, default=2, help="physics threads per run")
    ap.add_argument("--out", default="data/benchmarks/teachers")
    ap.add_argument(
        "--max-scope",
        choices=["episode", "cluster_finger"],
        default="episode",
        help="ContactExplorer's running maxima: per episode (paper) or per (copy, cluster, "
        "finger) (authors' code); the same for single_state on a one-finger task",
    )
    ap.add_argument(
        "--stop-success",
        type=float,
        default=None,
        help="stop a run once an evaluation reaches this success rate (sweeps over fresh "
        "seeds: solved runs free their core; 0.95 on Box Push means both starts solved)",
    )
    ap.add_argument(
        "--report-only",
        action="store_true",
        help="only read finished runs; never train or resume one (safe while others train)",
    )
    args = ap.parse_args()
    out = Path(args.out)
    rows = []
    for seed in args.seeds:  # seed-major: partial results already compare the methods
        for method in args.methods:
            cfg = TeacherConfig(
                task=args.task,
                method=method,
                seed=seed,
                total_steps=args.total_steps,
                num_envs=args.num_envs,
                threads=args.threads,
                out=out,
                progress=False,
                stop_success=args.stop_success,
                explorer=ContactExplorerConfig(max_scope=args.max_scope),
            )
            summary_path = cfg.run_dir() / "summary.json"
            if summary_path.exists():
                summary = json.loads(summary_path.read_text())
            elif args.report_only:
                print(f"{args.task} {method:<17} seed {seed}: unfinished, left out", flush=True)
                continue
            else:
                resume = (cfg.run_dir() / "last.safetensors").exists()
                summary = TeacherRun(TeacherConfig(**{**vars(cfg), "resume": resume})).run()
            s70 = summary["steps_to_70pct"]
            sides = ""
            if args.task == "box_push":
                left, right = box_push_success_by_start(cfg.run_dir() / "best.safetensors")
                summary["success_by_start"] = {"-x": left, "+x": right}
                sides = f"  (best policy: -x start {100 * left:3.0f}%, +x {100 * right:3.0f}%)"
            rows.append(summary)
            print(
                f"{args.task} {method:<17} seed {seed}: best {100 * summary['best_success']:5.1f}%"
                f"  final {100 * summary['evals'][-1][1]:5.1f}%"
                f"  at 40% {100 * (summary['success_at_40pct'] or 0):5.1f}%"
                f"  steps to 70% {'-' if s70 is None else f'{s70:,}'}"
                f"  ({summary['steps']:,} steps, {summary['wall_s'] / 60:.1f} min){sides}",
                flush=True,
            )
    if not rows:
        raise SystemExit("no finished run to report (nothing written)")
    print("mean over seeds:")
    for method in args.methods:
        mine = [r for r in rows if r["method"] == method]
        if not mine:
            continue
        best = statistics.mean(r["best_success"] for r in mine)
        final = statistics.mean(r["evals"][-1][1] for r in mine)
        wall = statistics.mean(r["wall_s"] for r in mine) / 60
        print(
            f"  {method:<17} best {100 * best:5.1f}%  final {100 * final:5.1f}%  "
            f"{wall:.1f} min/run  ({len(mine)} seeds)"
        )

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for i, method in enumerate(args.methods):
        for j, r in enumerate(x for x in rows if x["method"] == method):
            steps, sr = zip(*r["evals"], strict=True)
            ax.plot(steps, sr, color=f"C{i}", alpha=0.8, label=method if j == 0 else None)
    ax.set(xlabel="environment steps", ylabel="evaluation success rate", ylim=(-0.02, 1.02))
    ax.set_title(f"{args.task}: {' vs '.join(args.methods)}")
    ax.legend()
    fig.tight_layout()
    # A report with runs left out must not replace a complete one.
    partial = "_partial" if len(rows) < len(args.seeds) * len(args.methods) else ""
    png = out / f"{args.task}_{'_vs_'.join(args.methods)}{partial}.png"
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    (out / f"{args.task}_summary{partial}.json").write_text(json.dumps(rows, indent=2))
    print(f"wrote {png}")


if __name__ == "__main__":
    main()
