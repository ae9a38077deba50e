"""The `pipeline teacher` runner: tiny end-to-end runs, outputs, resume, bad input."""

import json
import signal
import subprocess
import sys
import time

import pytest
import torch

from pipeline.cli import main
from pipeline.sim.tasks import make_task
from pipeline.teacher.bonuses import METHODS
from pipeline.teacher.checkpoint import CheckpointError, load_checkpoint
from pipeline.teacher.ppo import PPOConfig
from pipeline.teacher.train import TeacherConfig, TeacherRun, load_teacher, paper_figures

TINY = dict(task="box_push", num_envs=4, eval_envs=2, threads=1, progress=False)
SMALL_PPO = PPOConfig(hidden=(32, 32), epochs=1, minibatches=1)


def tiny(tmp_path, **kw) -> TeacherConfig:
    args = {**TINY, "out": tmp_path, "total_steps": 64, "ppo": SMALL_PPO, **kw}
    return TeacherConfig(**args)


def test_cli_teacher_runs_end_to_end(tmp_path, capsys):
    main(
        [
            "teacher", "--task", "box_push", "--num-envs", "4", "--total-steps", "128",
            "--eval-envs", "2", "--threads", "1", "--out", str(tmp_path), "--no-progress",
            "--ppo.hidden", "32", "32",
        ]
    )  # fmt: skip
    d = tmp_path / "box_push" / "contact_explorer" / "seed0"
    for name in (
        "last.safetensors", "best.safetensors", "learning_curve.png", "coverage.png", "summary.json"
    ):  # fmt: skip
        assert (d / name).is_file(), name
    assert any((d / "tb").iterdir())
    recs = [json.loads(line) for line in (d / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in recs if "ppo/kl" in r] == [64, 128]
    assert "bonus/contact_reward" in recs[1] and "bonus_update/coverage" in recs[1]
    # Every method logs the hand's contact rate; the explorer's (distance and force) is a subset.
    assert 0.0 <= recs[1]["bonus/contact_rate"] <= recs[1]["task/contact_rate"] <= 1.0
    assert recs[1]["sim/unstable_rate"] == 0.0  # copies reset for unstable physics (none here)
    out = capsys.readouterr().out
    assert "best success" in out and str(d / "learning_curve.png") in out
    assert str(d / "coverage.png") in out
    summary = json.loads((d / "summary.json").read_text())
    assert summary["steps"] == 128 and [s for s, _ in summary["evals"]] == [0, 64, 128]
    # best.safetensors holds the policy only (what collection loads), last everything.
    best, meta = load_checkpoint(d / "best.safetensors")
    assert best and all(k.startswith("policy/") for k in best)
    assert not any(k.startswith("opt/") for k in meta)
    model, _ = load_teacher(d / "best.safetensors", task="box_push")
    assert model.obs_dim == make_task("box_push").privileged_dim
    assert any(k.startswith("bonus/") for k in load_checkpoint(d / "last.safetensors")[0])


@pytest.mark.parametrize("method", sorted(METHODS))
def test_every_method_trains_and_checkpoints(tmp_path, method):
    summary = TeacherRun(tiny(tmp_path, method=method)).run()
    assert summary["steps"] == 64
    last = tmp_path / "box_push" / method / "seed0" / "last.safetensors"
    assert last.is_file()
    assert last.stat().st_mode & 0o777 == 0o644  # an ordinary file, not mkstemp's 0600


def test_resume_restores_counters_hash_and_normalisers_exactly(tmp_path):
    first = TeacherRun(tiny(tmp_path, total_steps=128))
    first_wall = first.run()["wall_s"]
    resumed = TeacherRun(tiny(tmp_path, total_steps=192, resume=True))
    assert resumed.step == 128 and resumed.iteration == 2
    assert 0 < resumed.wall_before <= first_wall  # the first process's time carries over
    a, b = first.bonus.state_dict(), resumed.bonus.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert first.bonus.counts.sum() == resumed.bonus.counts.sum()
    pa, pb = first.ppo.model.state_dict(), resumed.ppo.model.state_dict()
    assert all(torch.equal(pa[k], pb[k]) for k in pa)  # incl. obs / value normalisers
    oa, ob = first.ppo.optimizer.state_dict(), resumed.ppo.optimizer.state_dict()
    assert all(
        torch.equal(oa["state"][i][k], ob["state"][i][k])
        for i in oa["state"]
        for k in oa["state"][i]
    )
    assert resumed.ppo.lr == first.ppo.lr
    hash_a = first.bonus.hash.optimizer.state_dict()["state"]
    hash_b = resumed.bonus.hash.optimizer.state_dict()["state"]
    assert all(torch.equal(hash_a[i]["exp_avg"], hash_b[i]["exp_avg"]) for i in hash_a)
    resumed.run()
    d = tmp_path / "box_push" / "contact_explorer" / "seed0"
    steps = [json.loads(x)["step"] for x in (d / "metrics.jsonl").read_text().splitlines()]
    trained = [s for s in steps if s > 0]
    assert trained == sorted(set(trained)) and trained[-1] == 192  # no step logged twice


def test_an_existing_run_is_not_overwritten(tmp_path):
    TeacherRun(tiny(tmp_path)).run()
    with pytest.raises(FileExistsError, match="--resume"):
        TeacherRun(tiny(tmp_path))


def test_bad_input_gets_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match="unknown task"):
        TeacherRun(tiny(tmp_path, task="nope"))
    with pytest.raises(ValueError, match="unknown method"):
        TeacherRun(tiny(tmp_path, method="nope"))
    with pytest.raises(CheckpointError, match="no checkpoint"):
        TeacherRun(tiny(tmp_path, resume=True))
    TeacherRun(tiny(tmp_path)).run()
    ckpt = tmp_path / "box_push" / "contact_explorer" / "seed0" / "last.safetensors"
    good = ckpt.read_bytes()
    ckpt.write_bytes(good[: len(good) // 3])
    with pytest.raises(CheckpointError, match="corrupt"):
        TeacherRun(tiny(tmp_path, resume=True))
    ckpt.write_bytes(good)
    with pytest.raises(CheckpointError, match="shape"):
        TeacherRun(tiny(tmp_path, resume=True, ppo=PPOConfig(hidden=(16, 16))))


def test_paper_figures():
    evals = [(0, 0.0), (400, 0.5), (600, 0.75), (1000, 0.9)]
    f = paper_figures(evals, 1000)
    assert f == {"best_success": 0.9, "success_at_40pct": 0.5, "steps_to_70pct": 600}
    assert paper_figures([(0, 0.1)], 10)["steps_to_70pct"] is None


def test_a_non_finite_bonus_stops_the_run_and_keeps_the_last_checkpoint(tmp_path):
    TeacherRun(tiny(tmp_path)).run()
    run = TeacherRun(tiny(tmp_path, resume=True, total_steps=128))
    ckpt = run.dir / "last.safetensors"
    before = ckpt.read_bytes()

    def broken(explores, dones, obs=None, actions=None):
        return torch.full(dones.shape, float("nan")), {}

    run.bonus.compute_rollout = broken
    with pytest.raises(FloatingPointError, match=r"non-finite reward.*intact"):
        run.run()
    assert ckpt.read_bytes() == before


def test_staggered_starts_spread_the_first_episodes_over_their_phases():
    from pipeline.sim.batch import BatchedSim
    from pipeline.sim.tasks.box_push import BoxPush, BoxPushConfig
    from pipeline.teacher.train import stagger_episodes

    horizon = 20
    sim = BatchedSim(BoxPush(BoxPushConfig(episode_steps=horizon)), num_envs=32, seed=0, threads=1)
    sim.reset()
    stagger_episodes(sim, torch.Generator().manual_seed(0))
    first_end = torch.full((32,), -1)
    for t in range(horizon):
        res = sim.step(torch.zeros(32, 2))
        done = res.terminated | res.truncated
        first_end = torch.where((first_end < 0) & done, torch.tensor(t + 1), first_end)
    assert (first_end > 0).all()  # every first episode ended within one horizon
    assert len(set(first_end.tolist())) >= 10  # at many different steps, not all together
    # After that every copy runs full episodes again.
    assert (sim.steps < horizon).all()
    sim.close()


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_saves_a_checkpoint_and_says_how_to_resume(tmp_path, sig, code):
    def start(*extra):
        cmd = [
            sys.executable, "-m", "pipeline.cli", "teacher", "--task", "box_push",
            "--num-envs", "4", "--total-steps", "10000000", "--eval-envs", "2", "--threads", "1",
            "--out", str(tmp_path), "--no-progress", "--ppo.hidden", "32", "32", *extra,
        ]  # fmt: skip
        return subprocess.Popen(cmd, stderr=subprocess.PIPE, text=True)

    def iterations() -> int:
        f = tmp_path / "box_push" / "contact_explorer" / "seed0" / "metrics.jsonl"
        return sum(1 for _ in f.open()) if f.exists() else 0

    def interrupt(proc, after: int) -> str:
        deadline = time.time() + 120
        while iterations() < after and time.time() < deadline and proc.poll() is None:
            time.sleep(0.2)
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=120)
        assert proc.returncode == code, err
        assert "Traceback" not in err
        return err

    err = interrupt(start(), after=3)
    ckpt = tmp_path / "box_push" / "contact_explorer" / "seed0" / "last.safetensors"
    assert ckpt.is_file() and "resume with: pipeline teacher" in err and "--resume" in err
    steps = json.loads((ckpt.parent / "metrics.jsonl").read_text().splitlines()[-1])["step"]
    err = interrupt(start("--resume"), after=iterations() + 2)  # it continues from there
    last = json.loads((ckpt.parent / "metrics.jsonl").read_text().splitlines()[-1])["step"]
    assert last > steps


@pytest.mark.parametrize(
    "args, message",
    [
        (["--ppo.lr", "inf"], r"--ppo\.lr: inf is not a finite number"),
        (["--bonus-weight", "nan"], "--bonus-weight: nan is not a finite number"),
        (["--num-envs", "1000000"], r"--num-envs: 1e\+06 is outside \[1, 8192\]"),
        (["--ppo.gamma", "1.5"], "--ppo.gamma"),
    ],
)
def test_bad_numbers_are_refused_before_any_work(args, message, tmp_path):
    with pytest.raises(ValueError, match=message):
        main(["teacher", "--out", str(tmp_path), *args])
    assert not any(tmp_path.iterdir())


def test_an_unwritable_output_is_refused_before_any_work(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    with pytest.raises(ValueError, match="is not writable"):
        main(["teacher", "--task", "box_push", "--out", str(blocker / "runs")])


def test_coverage_picture_colours_touched_regions_and_names_the_fingers(tmp_path):
    import matplotlib.image

    from pipeline.teacher.coverage_plot import plot_coverage, top_clusters

    counts = torch.zeros(4, 2, 3)
    counts[2, 0, 1] = 50.0  # cluster 2: finger 0 touched region 1 often
    counts[1, 1, 0] = 3.0
    assert top_clusters(counts, 3) == [2, 1]  # clusters without contacts are left out
    assert top_clusters(torch.zeros(4, 2, 3), 3) == [0]  # nothing touched: still one row
    gen = torch.Generator().manual_seed(0)
    points = torch.rand(60, 3, generator=gen)
    regions = torch.arange(60) % 3
    records = [
        {"step": s, "bonus_update/clusters_in_use": 2.0, "bonus_update/contact_rate_finger0": 0.1}
        for s in (10, 20)
    ]
    path = plot_coverage(counts, points, regions, records, tmp_path / "c.png", "t", ["a", "b"])
    image = matplotlib.image.imread(path)
    assert image.shape[0] > 200 and image.shape[1] > 200 and not (tmp_path / "c.tmp.png").exists()


def test_a_run_stops_once_an_evaluation_reaches_stop_success(tmp_path):
    cfg = tiny(tmp_path, total_steps=640, eval_every=64, stop_success=0.0)
    summary = TeacherRun(cfg).run()
    assert summary["steps"] == 64 and summary["stopped_at_success"]  # the first evaluation
    assert [s for s, _ in summary["evals"]] == [0, 64]
    full = TeacherRun(tiny(tmp_path / "b", total_steps=128)).run()
    assert full["steps"] == 128 and not full["stopped_at_success"]
    with pytest.raises(ValueError, match="stop-success"):
        tiny(tmp_path, stop_success=1.5)


def test_the_entropy_bonus_is_the_tasks_unless_given(tmp_path, monkeypatch):
    import dataclasses

    from pipeline.sim.tasks.box_push import BoxPush

    monkeypatch.setattr(BoxPush, "ppo_entropy_coef", 0.02)
    run = TeacherRun(tiny(tmp_path / "a"))
    assert run.cfg.ppo.entropy_coef == run.ppo.cfg.entropy_coef == 0.02
    run.run()
    assert json.loads((run.dir / "config.json").read_text())["ppo"]["entropy_coef"] == 0.02
    given = dataclasses.replace(SMALL_PPO, entropy_coef=0.0)
    assert TeacherRun(tiny(tmp_path / "b", ppo=given)).ppo.cfg.entropy_coef == 0.0


def test_per_group_advantages_take_the_explorers_clusters(tmp_path, monkeypatch):
    import dataclasses

    from pipeline.teacher.ppo import PPO

    seen = []
    update = PPO.update

    def spy(self, last_obs, groups=None):
        seen.append(groups)
        return update(self, last_obs, groups)

    monkeypatch.setattr(PPO, "update", spy)
    ppo = dataclasses.replace(SMALL_PPO, adv_norm="group")
    run = TeacherRun(tiny(tmp_path, ppo=ppo))
    run.run()
    assert json.loads((run.dir / "config.json").read_text())["ppo"]["adv_norm"] == "group"
    n_clusters = run.bonus.num_clusters
    for g in seen:  # (T, N) state clusters of the rollout's transitions
        assert g.shape == (SMALL_PPO.rollout_steps, 4) and 0 <= int(g.min()) <= int(g.max())
        assert int(g.max()) < n_clusters
    assert TeacherRun(tiny(tmp_path / "b")).ppo.cfg.adv_norm == "batch"  # the task's default
    # A method without state clusters: refused when asked for, the usual when a task's default.
    with pytest.raises(ValueError, match="needs state clusters"):
        TeacherRun(tiny(tmp_path / "c", method="tr", ppo=ppo))
    from pipeline.sim.tasks.box_push import BoxPush

    monkeypatch.setattr(BoxPush, "ppo_adv_norm", "group")
    tr = TeacherRun(tiny(tmp_path / "d", method="tr"))
    assert tr.ppo.cfg.adv_norm == tr.cfg.ppo.adv_norm == "batch"
    assert TeacherRun(tiny(tmp_path / "e")).ppo.cfg.adv_norm == "group"


def test_correlated_noise_is_the_tasks_default_and_restarts_with_each_episode(
    tmp_path, monkeypatch
):
    """An unset --ppo.noise-correlation takes the task's; the runner restarts a copy's noise
    when its episode ends, and records the resolved value."""
    import dataclasses

    from pipeline.sim.tasks.box_push import BoxPush
    from pipeline.teacher.ppo import PPO

    ended: list[torch.Tensor] = []
    restart = PPO.episodes_ended

    def spy(self, done):
        ended.append(done.clone())
        return restart(self, done)

    monkeypatch.setattr(PPO, "episodes_ended", spy)
    monkeypatch.setattr(BoxPush, "ppo_noise_correlation", 0.8)
    # Episodes of 8 steps, so that some end within the 64 steps.
    run = TeacherRun(tiny(tmp_path, total_steps=128, task="box_push:episode_steps=8"))
    run.run()
    assert run.dir.relative_to(tmp_path).parts[-3] == "box_push@episode_steps=8"  # no ':'
    assert json.loads((run.dir / "config.json").read_text())["ppo"]["noise_correlation"] == 0.8
    assert run.ppo.noise is not None and run.ppo.noise.shape == (4, 2)
    assert len(ended) == 128 // 4 and any(bool(d.any()) for d in ended)
    explicit = dataclasses.replace(SMALL_PPO, noise_correlation=0.0)
    assert TeacherRun(tiny(tmp_path / "b", ppo=explicit)).ppo.cfg.noise_correlation == 0.0
    with pytest.raises(ValueError, match="noise-correlation"):
        tiny(tmp_path / "c", ppo=dataclasses.replace(SMALL_PPO, noise_correlation=1.0))


def test_run_folders_name_task_options_without_colons_and_find_older_ones(tmp_path):
    from pipeline.config import run_folder, task_folder

    assert task_folder("retrieval:start=pre_contact") == "retrieval@start=pre_contact"
    assert task_folder("singulation") == "singulation"
    want = tmp_path / "retrieval@start=pre_contact" / "tr" / "seed1"
    assert run_folder(tmp_path, "retrieval:start=pre_contact", "tr", 1) == want
    # A run folder of the earlier naming (with the ':') is where such a run resumes ...
    legacy = tmp_path / "retrieval:start=pre_contact" / "tr" / "seed1"
    legacy.mkdir(parents=True)
    assert run_folder(tmp_path, "retrieval:start=pre_contact", "tr", 1) == legacy
    # ... unless the new one exists too.
    want.mkdir(parents=True)
    assert run_folder(tmp_path, "retrieval:start=pre_contact", "tr", 1) == want
