"""`pipeline report DIR`: the paper's tables and learning curves from a folder of teacher runs.

Reads every teacher run under DIR (a `pipeline sweep`'s folder, or any `--out` of `pipeline
teacher`; a run is a folder with `config.json` and `metrics.jsonl`), groups them by (variant,
task, method), where the variant is the part of the path above `<task>/<method>/seed<k>` (a
sweep's option overrides), and writes into DIR (or --out):

    report.md / report.csv / report.tex   per group: runs (finished / all), best success and
                                          success at 40% of training (mean +- std over seeds),
                                          steps to 70% (mean over the runs that got there)
    runs.csv                              one row per run, the same figures
    curves_<task>.png                     evaluation success per method: each seed (thin),
                                          the mean and a +-1 std band where every seed counts
                                          (the paper's figure), dashed where only some do

Box Push runs also get the success of their best policy from each start (64 seeded episodes per
run, cached beside the checkpoint), and a group counts the runs that solve both starts (each at
>= 90%). Unfinished runs (still training, or killed) are read as far as they got and marked; the
report works while a sweep runs.
"""

from __future__ import annotations

import csv
import json
import statistics
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tyro

BOTH_STARTS = 0.9  # Box Push: a start counts as solved at this success of the best policy
BY_START_FILE = "success_by_start.json"


@dataclass
class Run:
    """One teacher run as read from its folder."""

    dir: Path
    variant: str
    task: str
    method: str
    seed: int
    total_steps: int
    evals: list[tuple[int, float]]
    finished: bool
    steps: int
    stopped_at_success: bool = False
    wall_s: float | None = None
    by_start: dict[str, float] | None = None
    figures: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return "/".join(x for x in (self.variant, self.task, self.method) if x)


class ReportError(ValueError):
    """Nothing to report, or an unreadable run folder (the message names it)."""


def find_runs(root: Path) -> list[Run]:
    """Every teacher run under `root`, sorted by (variant, task, method, seed)."""
    from pipeline.teacher.train import paper_figures

    root = Path(root)
    if not root.is_dir():
        raise ReportError(f"{root} is not a folder of teacher runs")
    runs = []
    for cfg_path in sorted(root.rglob("config.json")):
        d = cfg_path.parent
        if not (d / "metrics.jsonl").is_file():
            continue
        try:
            cfg = json.loads(cfg_path.read_text())
            rows = [json.loads(x) for x in (d / "metrics.jsonl").read_text().splitlines() if x]
        except (OSError, ValueError) as e:
            raise ReportError(f"{d}: unreadable run ({e})") from e
        if "task" not in cfg or "method" not in cfg:
            continue  # not a teacher run (a student's folder, say)
        rel = d.relative_to(root).parts
        variant = "/".join(rel[:-3]) if len(rel) >= 3 else ""
        evals = [(int(r["step"]), float(r["eval_success"])) for r in rows if "eval_success" in r]
        summary_path = d / "summary.json"
        summary = json.loads(summary_path.read_text()) if summary_path.is_file() else None
        done_steps = int(summary["steps"]) if summary else 0
        steps = max([done_steps, *(int(r["step"]) for r in rows)])
        stopped = bool(summary and summary.get("stopped_at_success"))
        total = int(cfg["total_steps"])
        # A summary is written when a run ends; one resumed to a larger budget (the config says
        # so) keeps its old summary until it ends again, and is unfinished meanwhile.
        finished = summary is not None and (done_steps >= total or stopped)
        run = Run(
            dir=d, variant=variant, task=str(cfg["task"]), method=str(cfg["method"]),
            seed=int(cfg.get("seed", 0)), total_steps=total, evals=evals,
            finished=finished, steps=steps,
            stopped_at_success=stopped,
            wall_s=summary.get("wall_s") if summary else None,
        )  # fmt: skip
        run.figures = paper_figures(evals, run.total_steps)
        # An unfinished run's figure at 40% only counts once it got past 40%.
        if not run.finished and steps < 0.4 * run.total_steps:
            run.figures["success_at_40pct"] = None
        runs.append(run)
    runs.sort(key=lambda r: (r.variant, r.task, r.method, r.seed))
    return runs


def box_push_success_by_start(policy: Path, episodes: int = 64, seed: int = 20_000):
    """Deterministic success of a Box Push policy from the -x and from the +x start.

    The diagnostic's point is whether a method solves both starts; the overall rate cannot
    tell one side solved (50%) from both half solved.
    """
    import torch

    from pipeline.sim.batch import BatchedSim
    from pipeline.teacher.train import load_teacher

    model, _ = load_teacher(policy, "box_push")
    with torch.no_grad(), BatchedSim("box_push", num_envs=episodes, seed=seed, threads=1) as sim:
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


def add_box_push_starts(run: Run) -> None:
    """Fill `run.by_start` from its best policy (cached beside it, keyed by the file's
    size and mtime so a run that goes on is measured again)."""
    best = run.dir / "best.safetensors"
    if not run.task.startswith("box_push") or not best.is_file():
        return
    st = best.stat()
    key = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
    cache = run.dir / BY_START_FILE
    if cache.is_file():
        try:
            data = json.loads(cache.read_text())
            if data.get("policy") == key:
                run.by_start = data["success"]
                return
        except (OSError, ValueError, KeyError):
            pass  # measured again below
    left, right = box_push_success_by_start(best)
    run.by_start = {"-x": left, "+x": right}
    tmp = cache.with_suffix(".tmp")
    tmp.write_text(json.dumps({"policy": key, "success": run.by_start}, indent=2))
    tmp.replace(cache)


# ----- tables ---------------------------------------------------------------------------------


def _mean_std(xs: list[float]) -> tuple[float | None, float | None]:
    if not xs:
        return None, None
    return statistics.mean(xs), (statistics.stdev(xs) if len(xs) > 1 else None)


def group_rows(runs: list[Run]) -> list[dict[str, Any]]:
    """One row per (variant, task, method): counts and the paper's figures over seeds."""
    groups: dict[tuple[str, str, str], list[Run]] = {}
    for r in runs:
        groups.setdefault((r.variant, r.task, r.method), []).append(r)
    rows = []
    for (variant, task, method), rs in groups.items():
        best = [r.figures["best_success"] for r in rs if r.figures["best_success"] is not None]
        at40 = [
            r.figures["success_at_40pct"] for r in rs if r.figures["success_at_40pct"] is not None
        ]
        s70 = [r.figures["steps_to_70pct"] for r in rs if r.figures["steps_to_70pct"] is not None]
        row: dict[str, Any] = {
            "variant": variant, "task": task, "method": method, "runs": len(rs),
            "finished": sum(r.finished for r in rs),
            "best_mean": _mean_std(best)[0], "best_std": _mean_std(best)[1],
            "at40_mean": _mean_std(at40)[0], "at40_std": _mean_std(at40)[1], "at40_n": len(at40),
            "steps70_mean": _mean_std(s70)[0], "steps70_reached": len(s70),
            "seeds": " ".join(str(r.seed) for r in rs),
        }  # fmt: skip
        measured = [r for r in rs if r.by_start is not None]
        if measured:
            row["both_starts"] = sum(min(r.by_start.values()) >= BOTH_STARTS for r in measured)
            row["both_starts_of"] = len(measured)
        rows.append(row)
    return rows


def _pct(mean: float | None, std: float | None) -> str:
    if mean is None:
        return "-"
    return f"{100 * mean:.1f}" + ("" if std is None else f" ± {100 * std:.1f}")


def _steps(row: dict[str, Any]) -> str:
    m = row["steps70_mean"]
    return "-" if m is None else f"{m / 1e6:.2f}M ({row['steps70_reached']}/{row['runs']})"


def markdown(rows: list[dict[str, Any]], runs: list[Run]) -> str:
    """The group table, then one line per run."""
    has_starts = any("both_starts" in r for r in rows)
    head = ["variant", "task", "method", "runs (finished)", "best success %",
            "success at 40% %", "steps to 70% (reached)"]  # fmt: skip
    if has_starts:
        head.append(f"both starts >= {100 * BOTH_STARTS:.0f}%")
    lines = ["| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for r in rows:
        cells = [r["variant"] or "-", r["task"], r["method"], f"{r['runs']} ({r['finished']})",
                 _pct(r["best_mean"], r["best_std"]), _pct(r["at40_mean"], r["at40_std"]),
                 _steps(r)]  # fmt: skip
        if has_starts:
            cells.append(f"{r['both_starts']}/{r['both_starts_of']}" if "both_starts" in r else "-")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "Mean ± std over seeds (sample std); unfinished runs count as far as they got.",
              "", "| run | seed | steps | best % | at 40% % | steps to 70% | by start (-x / +x) |",
              "| --- | --- | --- | --- | --- | --- | --- |"]  # fmt: skip
    for run in runs:
        f = run.figures
        state = "" if run.finished else " (unfinished)"
        state = " (stopped at target)" if run.stopped_at_success else state
        starts = "-"
        if run.by_start is not None:
            starts = f"{100 * run.by_start['-x']:.0f} / {100 * run.by_start['+x']:.0f}"
        s70 = "-" if f["steps_to_70pct"] is None else f"{f['steps_to_70pct']:,}"
        lines.append(
            f"| {run.label} | {run.seed} | {run.steps:,}{state} | {_pct(f['best_success'], None)}"
            f" | {_pct(f['success_at_40pct'], None)} | {s70} | {starts} |"
        )
    return "\n".join(lines) + "\n"


def latex(rows: list[dict[str, Any]]) -> str:
    """A booktabs table of the groups (the paper's Table 1 layout)."""

    def pct(m, s):
        if m is None:
            return "--"
        return f"{100 * m:.1f}" + ("" if s is None else f" $\\pm$ {100 * s:.1f}")

    def esc(x: str) -> str:
        return x.replace("_", r"\_")

    out = [r"\begin{tabular}{lllrrrr}", r"\toprule",
           r"variant & task & method & runs & best success (\%) & at 40\% (\%) & steps to 70\% \\",
           r"\midrule"]  # fmt: skip
    for r in rows:
        s70 = "--" if r["steps70_mean"] is None else f"{r['steps70_mean'] / 1e6:.2f}M"
        out.append(
            f"{esc(r['variant'] or '-')} & {esc(r['task'])} & {esc(r['method'])} & {r['runs']} & "
            f"{pct(r['best_mean'], r['best_std'])} & {pct(r['at40_mean'], r['at40_std'])} & "
            f"{s70} \\\\"
        )
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n"


def _write_csv(path: Path, rows: list[dict[str, Any]]) -> None:
    keys: list[str] = []
    for r in rows:
        keys += [k for k in r if k not in keys]
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=keys)
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


# ----- curves ---------------------------------------------------------------------------------


def curve_band(runs: list[Run]) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(steps, mean, std, count) of the evaluation success over `runs` on the union of their
    evaluation steps. A run holds its last evaluation until its end; a finished run (or one
    stopped at its target) holds it to the budget, an unfinished one stops counting there."""
    steps = {s for r in runs for s, _ in r.evals} | {r.total_steps for r in runs if r.finished}
    grid = np.array(sorted(steps), dtype=np.int64)
    vals = np.full((len(runs), len(grid)), np.nan)
    for i, r in enumerate(runs):
        if not r.evals:
            continue
        s, v = np.array([e[0] for e in r.evals]), np.array([e[1] for e in r.evals])
        idx = np.searchsorted(s, grid, side="right") - 1
        # (A run's last evaluation can land past its budget: it ends on a whole iteration.)
        end = max(r.total_steps, int(s[-1])) if r.finished else s[-1]
        ok = (idx >= 0) & (grid <= end)
        vals[i, ok] = v[idx[ok]]
    count = np.sum(~np.isnan(vals), axis=0)
    with warnings.catch_warnings():  # columns without any run are NaN, on purpose
        warnings.simplefilter("ignore", RuntimeWarning)
        mean = np.nanmean(vals, axis=0)
        std = np.nanstd(vals, axis=0)
    return grid, mean, std, count


def seed_spans(count: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Masks over a curve's steps: where all `n` seeds count (the mean and its band are drawn
    solid), and where only some do (dashed: a mean over fewer seeds, e.g. past the budget of the
    others, is another quantity). The dashed span also takes the last full step so it joins."""
    full = count == n
    part = (count > 0) & ~full
    if part.any() and full.any():
        joins = np.flatnonzero(full[:-1] & part[1:])
        part[joins] = True
    return full, part


def split_start(task: str) -> tuple[str, str]:
    """('retrieval:start=pre_contact') -> ('retrieval', 'start=pre_contact'). A start option is
    how a method begins (the paper's TR-PrePose is TR from a pre-contact start), not another
    task, so its runs are drawn on the task's figure beside the other methods."""
    from pipeline.sim.tasks import parse_task

    name, options = parse_task(task)
    start = options.pop("start", None)
    rest = ",".join(f"{k}={v}" for k, v in options.items())
    return (f"{name}:{rest}" if rest else name), (f"start={start}" if start else "")


def plot_curves(runs: list[Run], path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    groups: dict[str, list[Run]] = {}
    for r in runs:
        start = split_start(r.task)[1]
        method = f"{r.method} ({start})" if start else r.method
        groups.setdefault("/".join(x for x in (r.variant, method) if x), []).append(r)
    fig, ax = plt.subplots(figsize=(7, 4))
    for i, (name, rs) in enumerate(sorted(groups.items())):
        steps, mean, std, count = curve_band(rs)
        full, part = seed_spans(count, len(rs))
        for r in rs:  # each seed thin: success over seeds is often all-or-nothing
            if r.evals:
                s, v = zip(*r.evals, strict=True)
                ax.plot(s, v, color=f"C{i}", alpha=0.35, linewidth=0.8)
        label = f"{name} (mean of {len(rs)} seeds; thin: each seed)"
        ax.plot(np.where(full, steps, np.nan), mean, color=f"C{i}", label=label)
        ax.plot(np.where(part, steps, np.nan), mean, color=f"C{i}", linestyle="--")
        lo, hi = np.clip(mean - std, 0.0, 1.0), np.clip(mean + std, 0.0, 1.0)
        ax.fill_between(steps, lo, hi, where=full, color=f"C{i}", alpha=0.15, linewidth=0)
    ax.set(xlabel="environment steps", ylabel="evaluation success rate", ylim=(-0.02, 1.02))
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


# ----- the command ----------------------------------------------------------------------------


@dataclass(frozen=True)
class ReportConfig:
    """Tables and curves from a folder of teacher runs."""

    dir: tyro.conf.Positional[Path] = Path("data/sweeps/box_push")  # a sweep's or teacher's out
    out: Path | None = None  # default: DIR
    by_start: bool = True  # Box Push: measure each run's best policy from both starts


def make_report(cfg: ReportConfig) -> dict[str, Any]:
    """Write the report files; returns the group rows and the paths."""
    runs = find_runs(cfg.dir)
    if not runs:
        raise ReportError(f"no teacher runs under {cfg.dir} (folders with config.json and metrics)")
    if cfg.by_start:
        for r in runs:
            add_box_push_starts(r)
    rows = group_rows(runs)
    out = Path(cfg.out) if cfg.out is not None else Path(cfg.dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"md": out / "report.md", "csv": out / "report.csv", "tex": out / "report.tex",
             "runs_csv": out / "runs.csv"}  # fmt: skip
    _write_text(paths["md"], markdown(rows, runs))
    _write_csv(paths["csv"], rows)
    _write_text(paths["tex"], latex(rows))
    per_run = [
        {"variant": r.variant, "task": r.task, "method": r.method, "seed": r.seed,
         "steps": r.steps, "finished": r.finished, "stopped_at_success": r.stopped_at_success,
         **r.figures,
         **({f"start{k}": v for k, v in r.by_start.items()} if r.by_start else {})}
        for r in runs
    ]  # fmt: skip
    _write_csv(paths["runs_csv"], per_run)
    for task in sorted({split_start(r.task)[0] for r in runs}):
        safe = "".join(c if c.isalnum() or c in "-_" else "_" for c in task)
        png = out / f"curves_{safe}.png"
        plot_curves([r for r in runs if split_start(r.task)[0] == task], png, task)
        paths[f"curves_{task}"] = png
    return {"rows": rows, "runs": len(runs), "paths": {k: str(v) for k, v in paths.items()}}


def run_report(cfg: ReportConfig) -> dict[str, Any]:
    """`pipeline report`: write the files, print the table and the paths."""
    rep = make_report(cfg)
    print(Path(rep["paths"]["md"]).read_text().split("\n\n")[0])
    unfinished = sum(r["runs"] - r["finished"] for r in rep["rows"])
    print(
        f"report: {rep['runs']} runs in {len(rep['rows'])} groups"
        + (f" ({unfinished} unfinished, counted as far as they got)" if unfinished else "")
    )
    for k, v in rep["paths"].items():
        print(f"  {k:<9} {v}")
    return rep
