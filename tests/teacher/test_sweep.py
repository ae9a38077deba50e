"""`pipeline sweep` on a local Ray and `pipeline report` on its folder."""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.teacher.report import (
    ReportConfig,
    curve_band,
    find_runs,
    group_rows,
    make_report,
    seed_spans,
)
from pipeline.teacher.sweep import SweepConfig, SweepError, option_flags, plan, run_sweep

TINY = ("num-envs=2", "total-steps=64", "eval-envs=1", "ppo.hidden=16", "ppo.epochs=1",
        "ppo.minibatches=1")  # fmt: skip


def test_a_tiny_sweep_runs_skips_what_finished_and_resumes_what_did_not(tmp_path, capsys):
    cfg = SweepConfig(
        tasks=("box_push",), methods=("tr", "contact_explorer"), seeds=(0,), set=TINY,
        out=tmp_path, num_cpus=2, progress=False, report=False,
    )  # fmt: skip
    summary = run_sweep(cfg)
    assert summary["new"] == 2 and summary["failed"] == []
    for m in ("tr", "contact_explorer"):
        assert (tmp_path / "box_push" / m / "seed0" / "summary.json").is_file()
    # A killed run: its checkpoint is there, its summary not. A new seed joins the grid.
    (tmp_path / "box_push" / "tr" / "seed0" / "summary.json").unlink()
    grown = SweepConfig(**{**vars(cfg), "seeds": (0, 1), "methods": ("tr",), "report": True})
    summary = run_sweep(grown)
    assert (summary["finished"], summary["unfinished"], summary["new"]) == (0, 1, 1)
    assert summary["failed"] == []
    log = (tmp_path / "logs" / "box_push" / "tr" / "seed0.log").read_text()
    assert "--resume" in log.splitlines()[0]
    out = capsys.readouterr().out
    assert "report: 3 runs" in out and str(tmp_path / "report.md") in out
    again = run_sweep(grown)
    assert again["finished"] == 2 and again["new"] == again["unfinished"] == 0


def test_a_failing_run_is_reported_and_does_not_stop_the_others(tmp_path, capsys):
    cfg = SweepConfig(
        tasks=("box_push",), methods=("tr",), seeds=(0, 1), out=tmp_path, num_cpus=2,
        set=(*TINY, "ppo.clip=-1"), progress=False, report=False,
    )  # fmt: skip
    summary = run_sweep(cfg)
    assert len(summary["failed"]) == 2
    assert "--ppo.clip: -1 is outside" in capsys.readouterr().out


def test_sweep_files_and_flags_make_the_grid(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text(
        'out = "x"\ntasks = ["box_push"]\nmethods = ["tr", "hac"]\nseeds = [1, 2]\n'
        "[options]\nnum-envs = 8\nstagger-starts = false\n"
        '[variants.ent]\n"ppo.entropy-coef" = 0.01\n'
    )
    out, runs = plan(SweepConfig(file=f))
    assert str(out) == "x" and len(runs) == 8
    ent = [r for r in runs if r.variant == "ent"]
    assert len(ent) == 4 and ent[0].options["ppo.entropy-coef"] == 0.01
    assert option_flags(ent[0].options) == [
        "--num-envs", "8", "--no-stagger-starts", "--ppo.entropy-coef", "0.01"
    ]  # fmt: skip
    _, runs = plan(SweepConfig(file=f, seeds=(5,), set=("num-envs=4",)))
    assert {r.seed for r in runs} == {5} and runs[0].options["num-envs"] == "4"
    for bad, msg in [
        (SweepConfig(file=tmp_path / "none.toml"), "no sweep file"),
        (SweepConfig(tasks=("nope",), methods=("tr",), seeds=(0,)), "unknown task"),
        (SweepConfig(tasks=("box_push",), methods=("nope",), seeds=(0,)), "unknown method"),
        (SweepConfig(tasks=("box_push",), methods=("tr",), seeds=(0,), set=("seed=3",)), "per run"),
    ]:
        with pytest.raises((SweepError, ValueError), match=msg):
            plan(bad)


def _fake_run(root, variant, method, seed, evals, total=1000, finished=True, stopped=False):
    d = root / variant / "box_push" / method / f"seed{seed}"
    d.mkdir(parents=True)
    (d / "config.json").write_text(json.dumps({"task": "box_push", "method": method,
                                               "seed": seed, "total_steps": total}))  # fmt: skip
    (d / "metrics.jsonl").write_text(
        "".join(json.dumps({"step": s, "eval_success": v}) + "\n" for s, v in evals)
    )
    if finished:
        steps = evals[-1][0]
        (d / "summary.json").write_text(json.dumps({"steps": steps, "stopped_at_success": stopped}))


def test_report_gives_the_exact_figures(tmp_path):
    _fake_run(tmp_path, "", "a", 0, [(0, 0.0), (400, 0.5), (800, 0.75), (1000, 0.75)])
    _fake_run(tmp_path, "", "a", 1, [(0, 0.0), (400, 0.25), (600, 1.0)], stopped=True)
    _fake_run(tmp_path, "", "a", 2, [(0, 0.0), (200, 0.5)], finished=False)  # before 40%
    _fake_run(tmp_path, "v", "a", 0, [(0, 0.1), (1000, 0.2)])
    runs = find_runs(tmp_path)
    assert [(r.variant, r.seed) for r in runs] == [("", 0), ("", 1), ("", 2), ("v", 0)]
    rows = {r["variant"]: r for r in group_rows(runs)}
    a = rows[""]
    assert (a["runs"], a["finished"]) == (3, 2)
    assert a["best_mean"] == pytest.approx((0.75 + 1.0 + 0.5) / 3)
    assert a["at40_mean"] == pytest.approx((0.5 + 0.25) / 2) and a["at40_n"] == 2
    assert a["steps70_mean"] == pytest.approx((800 + 600) / 2) and a["steps70_reached"] == 2
    assert rows["v"]["best_std"] is None
    # Curves: the stopped run holds 1.0 to the budget, the unfinished one stops at its end.
    steps, mean, _, count = curve_band(runs[:3])
    assert list(steps) == [0, 200, 400, 600, 800, 1000]
    assert list(count) == [3, 3, 2, 2, 2, 2]
    assert mean[-1] == pytest.approx((0.75 + 1.0) / 2)
    rep = make_report(ReportConfig(dir=tmp_path, by_start=False))
    md = (tmp_path / "report.md").read_text()
    assert "| - | box_push | a | 3 (2) | 75.0 ± 25.0 | 37.5 ± 17.7 | 0.00M (2/3) |" in md
    assert (tmp_path / "report.tex").read_text().startswith(r"\begin{tabular}")
    assert (tmp_path / "curves_box_push.png").stat().st_size > 1000
    assert rep["runs"] == 4


def test_a_finished_runs_last_evaluation_past_its_budget_is_on_the_curve(tmp_path):
    """Runs end on whole iterations, so the final evaluation can land a little past the
    nominal budget: the curve keeps it (it is the run's last word)."""
    from pipeline.teacher.report import Run

    run = Run(
        dir=tmp_path, variant="", task="t", method="m", seed=0, total_steps=1000,
        evals=[(0, 0.1), (500, 0.2), (1024, 0.6)], finished=True, steps=1024,
    )  # fmt: skip
    steps, mean, _, count = curve_band([run])
    assert list(steps) == [0, 500, 1000, 1024]
    assert list(mean) == pytest.approx([0.1, 0.2, 0.2, 0.6]) and list(count) == [1, 1, 1, 1]


def test_the_mean_is_solid_only_where_every_seed_counts(tmp_path):
    """A run resumed past the others' budget must not turn the mean into that one seed's curve
    unmarked: past the shorter runs' end the mean is the dashed span."""
    from pipeline.teacher.report import Run, plot_curves

    short = Run(
        dir=tmp_path, variant="", task="t", method="m", seed=0, total_steps=1000,
        evals=[(0, 0.0), (500, 1.0), (1000, 1.0)], finished=True, steps=1000,
    )  # fmt: skip
    long = Run(
        dir=tmp_path, variant="", task="t", method="m", seed=1, total_steps=4000,
        evals=[(0, 0.0), (500, 0.0), (1000, 0.0), (1500, 0.0)], finished=False, steps=1600,
    )  # fmt: skip
    steps, mean, _, count = curve_band([short, long])
    assert list(steps) == [0, 500, 1000, 1500]
    full, part = seed_spans(count, 2)
    assert list(full) == [True, True, True, False]
    assert list(part) == [False, False, True, True]  # joins the solid span at 1000
    assert mean[-1] == 0.0  # the one seed left: why it is drawn apart
    assert list(seed_spans(np.array([1, 1]), 1)[1]) == [False, False]
    plot_curves([short, long], tmp_path / "c.png", "t")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_a_run_resumed_to_a_larger_budget_is_unfinished_until_it_ends_again(tmp_path):
    """Its summary.json is the old budget's until the new one is reached: the report reads the
    run as unfinished, as far as its metrics go."""
    evals = [(0, 0.0), (500, 0.0), (1000, 0.5), (1500, 0.5)]
    _fake_run(tmp_path, "", "a", 0, evals, total=2000, finished=False)
    d = tmp_path / "box_push" / "a" / "seed0"
    (d / "summary.json").write_text(json.dumps({"steps": 1000, "stopped_at_success": False}))
    (run,) = find_runs(tmp_path)
    assert not run.finished and run.steps == 1500
    steps, _, _, count = curve_band([run])
    assert list(steps) == [0, 500, 1000, 1500] and list(count) == [1, 1, 1, 1]  # not to 2000
    (d / "summary.json").write_text(json.dumps({"steps": 2048, "stopped_at_success": False}))
    assert find_runs(tmp_path)[0].finished


def test_a_start_option_is_drawn_beside_the_tasks_methods(tmp_path, monkeypatch):
    """TR-PrePose (`retrieval:start=pre_contact`, method tr) is a baseline on retrieval, not a
    task of its own: one figure holds it, its legend naming the start; other options keep
    their own figure."""
    from pipeline.teacher import report

    assert report.split_start("retrieval:start=pre_contact") == ("retrieval", "start=pre_contact")
    assert report.split_start("inhand:facing=down,start=x") == ("inhand:facing=down", "start=x")
    assert report.split_start("retrieval") == ("retrieval", "")
    for task, method in [("retrieval", "tr"), ("retrieval:start=pre_contact", "tr"),
                         ("inhand:facing=down", "tr")]:  # fmt: skip
        d = tmp_path / task.replace(":", "@") / method / "seed0"
        d.mkdir(parents=True)
        (d / "config.json").write_text(json.dumps({"task": task, "method": method, "seed": 0,
                                                   "total_steps": 1000}))  # fmt: skip
        (d / "metrics.jsonl").write_text(json.dumps({"step": 0, "eval_success": 0.0}) + "\n")
    drawn, plot = {}, report.plot_curves
    monkeypatch.setattr(report, "plot_curves",
                        lambda runs, path, title: drawn.update({path.name: runs}))  # fmt: skip
    report.make_report(report.ReportConfig(dir=tmp_path, by_start=False))
    assert sorted(drawn) == ["curves_inhand_facing_down.png", "curves_retrieval.png"]
    assert sorted(r.task for r in drawn["curves_retrieval.png"]) == [
        "retrieval", "retrieval:start=pre_contact"]  # fmt: skip
    plot(drawn["curves_retrieval.png"], tmp_path / "c.png", "retrieval")
    assert (tmp_path / "c.png").stat().st_size > 1000
