"""`pipeline teacher`: PPO teachers with an exploration bonus, evaluated, logged, resumable.

Writes under <out>/<task>/<method>/seed<k>/:
    config.json          the run's settings
    metrics.jsonl        one record per PPO iteration (evaluations included)
    tb/                  the same scalars as TensorBoard events
    learning_curve.png   evaluation and training success, return and bonus terms
    coverage.png         ContactExplorer's counter on the object per finger, cluster use and
                         contact rates (at every evaluation)
    last.safetensors     policy, normalisers, optimiser, bonus state (atomic, resumable)
    best.safetensors     the policy of the best evaluation (policy and normalisers only: ~2 MB,
                         what collection and evaluation load; small enough to commit)
    summary.json         best success rate, success at 40% of training, steps to 70%
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from pipeline.config import check_finite, check_range, check_writable, run_folder, task_folder
from pipeline.interrupt import Interrupted, StopRequests, resume_command
from pipeline.sim.tasks import DEFAULT_TASK, get_task_class
from pipeline.teacher.checkpoint import (
    CheckpointError,
    load_checkpoint,
    load_optimizer,
    load_state,
    module_optimizers,
    optimizer_tensors,
    save_checkpoint,
    state_tensors,
)
from pipeline.teacher.explorer import Bonus, ContactExplorerConfig, explore_rows
from pipeline.teacher.ppo import PPO, PPOConfig

RECENT = 200  # finished training episodes behind `train_success` and `episode_return`
# Simulated copies: each holds its own MjData (about 1 MB on the hand tasks with the batch's
# buffers), so 8192 already needs some 8 GB; more belongs on a GPU simulator.
MAX_ENVS = 8192


@dataclass(frozen=True)
class TeacherConfig:
    """Train a privileged-state PPO teacher with an exploration bonus.

    Methods: contact_explorer (the paper's), tr (task reward only), lhcc (learned hash
    code counts), hac (haptic curiosity), rnd_dist (RND over hand-object distances), and
    the ablations energy_only, contact_only, single_state (one global counter).
    """

    task: str = DEFAULT_TASK  # a registered task (`pipeline tasks`)
    method: str = "contact_explorer"  # exploration bonus; see `pipeline teacher --help`
    seed: int = 0
    total_steps: int = 2_000_000  # environment steps summed over all copies
    num_envs: int = 64  # simulated copies stepped together
    threads: int = 2  # physics worker threads, and torch's threads
    out: Path = Path("data/teachers")
    resume: bool = False  # continue the run in the output folder from its last checkpoint
    eval_every: int = 0  # environment steps between deterministic evaluations; 0: 1/20 of total
    eval_envs: int = 32  # copies (= episodes) per evaluation
    # Stop once an evaluation reaches this success rate (sweeps over seeds: a solved run frees
    # its core early; the summary says it stopped there). None: train the whole budget.
    stop_success: float | None = None
    checkpoint_seconds: float = 60.0  # also at every evaluation and at the end
    bonus_weight: float = 1.0  # reward = task reward + weight * bonus
    # The first episode of each copy ends after a random number of steps (its time-out, which
    # is bootstrapped), so the copies' episodes are spread over their phases. Without it all
    # copies start together, and every 16-step rollout holds one phase of the episode only
    # (on Box Push the contact rate then swung between 0 and 0.25 from one update to the next).
    stagger_starts: bool = True
    progress: bool = True  # progress bar
    ppo: PPOConfig = field(default_factory=PPOConfig)
    # ContactExplorer settings (its variants too); paper values by default.
    explorer: ContactExplorerConfig = field(default_factory=ContactExplorerConfig)

    def __post_init__(self) -> None:
        check_finite(self)
        check_range("num-envs", self.num_envs, 1, MAX_ENVS)
        check_range("threads", self.threads, 1, 256)
        check_range("total-steps", self.total_steps, 1)
        check_range("eval-envs", self.eval_envs, 1, MAX_ENVS)
        check_range("eval-every", self.eval_every, 0)
        if self.stop_success is not None:
            check_range("stop-success", self.stop_success, 0, 1)
        check_range("checkpoint-seconds", self.checkpoint_seconds, 1)
        check_range("bonus-weight", self.bonus_weight, 0)
        p = self.ppo
        check_range("ppo.lr", p.lr, p.lr_min, p.lr_max)
        check_range("ppo.lr-min", p.lr_min, 1e-12)
        check_range("ppo.gamma", p.gamma, 0, 1)
        check_range("ppo.gae-lambda", p.gae_lambda, 0, 1)
        check_range("ppo.clip", p.clip, 1e-6)
        if p.noise_correlation is not None and not 0 <= p.noise_correlation < 1:
            raise ValueError(
                f"--ppo.noise-correlation must be in [0, 1), got {p.noise_correlation}"
            )
        check_range("ppo.rollout-steps", p.rollout_steps, 1)
        check_range("ppo.epochs", p.epochs, 1)
        check_range("ppo.minibatches", p.minibatches, 1, self.num_envs * p.rollout_steps)

    def run_dir(self) -> Path:
        return run_folder(Path(self.out), self.task, self.method, self.seed)


def _jsonable(x: Any) -> Any:
    if dataclasses.is_dataclass(x):
        return {k: _jsonable(v) for k, v in dataclasses.asdict(x).items()}
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, Path):
        return str(x)
    return x


def paper_figures(evals: list[tuple[int, float]], total_steps: int) -> dict[str, float | None]:
    """The paper's three numbers from (step, success rate) evaluations."""
    if not evals:
        return {"best_success": None, "success_at_40pct": None, "steps_to_70pct": None}
    best = max(sr for _, sr in evals)
    at40 = [sr for s, sr in evals if s <= 0.4 * total_steps]
    reach = [s for s, sr in evals if sr >= 0.7]
    return {
        "best_success": best,
        "success_at_40pct": at40[-1] if at40 else None,
        "steps_to_70pct": reach[0] if reach else None,
    }


def stagger_episodes(sim, generator: torch.Generator) -> None:
    """Spread the copies' episodes over their phases: each copy's current episode is set to
    have run a uniform random number of steps in [0, episode_steps), so it times out early."""
    horizon = sim.cfg.episode_steps
    sim.steps[:] = torch.randint(0, horizon, (sim.num_envs,), generator=generator)


@torch.no_grad()
def evaluate(model, task: str, num_envs: int, seed: int, threads: int) -> dict[str, float]:
    """One deterministic episode on each of `num_envs` fresh copies: success rate, return."""
    from pipeline.sim.batch import BatchedSim

    with BatchedSim(task, num_envs=num_envs, seed=seed, threads=threads) as sim:
        res = sim.reset()
        finished = torch.zeros(num_envs, dtype=torch.bool)
        success = torch.zeros(num_envs, dtype=torch.bool)
        ret = torch.zeros(num_envs)
        for _ in range(sim.cfg.episode_steps + 1):
            res = sim.step(model.act(res.privileged, deterministic=True))
            ret += res.reward * ~finished
            done = res.terminated | res.truncated
            success |= res.success & ~finished
            finished |= done
            if finished.all():
                break
    return {"eval_success": float(success.float().mean()), "eval_return": float(ret.mean())}


def _per_iteration_tally() -> dict:
    """The rollout tallies reset after every iteration's log line."""
    return {"bonus": 0.0, "contact": 0.0, "terms": {}, "task_terms": {}, "steps": 0, "unstable": 0}


class _Log:
    """metrics.jsonl + TensorBoard; on resume both drop what came after the checkpoint."""

    def __init__(self, run_dir: Path, resume_step: int | None):
        self.path = run_dir / "metrics.jsonl"
        self.records: list[dict] = []
        if resume_step is not None and self.path.exists():
            for line in self.path.read_text().splitlines():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by the kill
                if rec.get("step", 0) <= resume_step:
                    self.records.append(rec)
        self._rewrite()
        from torch.utils.tensorboard import SummaryWriter

        self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=resume_step)

    def _rewrite(self) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text("".join(json.dumps(r) + "\n" for r in self.records))
        tmp.replace(self.path)

    def add(self, rec: dict) -> None:
        self.records.append(rec)
        with self.path.open("a") as f:
            f.write(json.dumps(rec) + "\n")
        for k, v in rec.items():
            if k != "step" and isinstance(v, (int, float)) and math.isfinite(v):
                self.tb.add_scalar(k, v, rec["step"])

    def close(self) -> None:
        self.tb.close()


def plot_curves(records: list[dict], path: Path, title: str) -> None:
    """Learning curves as a PNG (written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4))
    ev = [r for r in records if "eval_success" in r]
    ax = axes[0]
    ax.plot([r["step"] for r in ev], [r["eval_success"] for r in ev], "o-", label="evaluation")
    tr = [r for r in records if r.get("train_success") is not None]
    ax.plot([r["step"] for r in tr], [r["train_success"] for r in tr], alpha=0.6, label="training")
    ax.set(xlabel="environment steps", ylabel="success rate", ylim=(-0.02, 1.02), title=title)
    ax.legend()
    ax = axes[1]
    ret = [r for r in records if r.get("episode_return") is not None]
    ax.plot([r["step"] for r in ret], [r["episode_return"] for r in ret])
    ax.set(xlabel="environment steps", ylabel="task return per episode (training)")
    # How far from the goal the training copies are, per step: the rotation error on in-hand
    # tasks, the object-to-goal distance on the others.
    for key, label in (("task/rotation_error", "rad"), ("task/goal_distance", "m")):
        pts = [(r["step"], r[key]) for r in records if r.get(key) is not None]
        if pts:
            twin = ax.twinx()
            twin.plot(*zip(*pts, strict=True), "--", color="tab:red", alpha=0.7)
            twin.set_ylabel(f"{key.removeprefix('task/').replace('_', ' ')} ({label}), dashed")
            break
    ax = axes[2]
    keys = sorted({k for r in records for k in r if k.startswith("bonus/")})
    for k in keys:
        pts = [(r["step"], r[k]) for r in records if k in r]
        ax.plot(*zip(*pts, strict=True), label=k[len("bonus/") :])
    ax.set(xlabel="environment steps", ylabel="mean per step", title="bonus terms")
    if keys:
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=90)
    plt.close(fig)
    tmp.replace(path)


class TeacherRun:
    """One training run: simulation, PPO learner and bonus, with checkpoint and resume."""

    def __init__(self, cfg: TeacherConfig):
        from pipeline.sim.batch import BatchedSim
        from pipeline.teacher.bonuses import METHODS, explore_context, make_bonus

        task_cls = get_task_class(cfg.task)  # clear error on a wrong task name before any work
        # PPO settings left open are the task's (recorded resolved in config.json).
        task_ppo = {
            "entropy_coef": task_cls.ppo_entropy_coef,
            "std": task_cls.ppo_std,
            "adv_norm": task_cls.ppo_adv_norm,
            "noise_correlation": task_cls.ppo_noise_correlation,
        }
        unset = {k: v for k, v in task_ppo.items() if getattr(cfg.ppo, k) is None}
        asked_groups = cfg.ppo.adv_norm == "group"
        if unset:
            cfg = dataclasses.replace(cfg, ppo=dataclasses.replace(cfg.ppo, **unset))
        if cfg.method not in METHODS:
            raise ValueError(f"unknown method {cfg.method!r}; choose from {', '.join(METHODS)}")
        check_writable(cfg.out)  # before any simulation is built
        self.cfg = cfg
        self.dir = cfg.run_dir()
        self.ckpt = self.dir / "last.safetensors"
        if not cfg.resume and self.ckpt.exists():
            raise FileExistsError(
                f"{self.dir} already holds a run; pass --resume to continue it, or choose "
                "another --out or --seed"
            )
        if cfg.resume and not self.ckpt.exists():
            raise CheckpointError(f"--resume: no checkpoint at {self.ckpt}")
        torch.manual_seed(cfg.seed)
        self.sim = BatchedSim(cfg.task, num_envs=cfg.num_envs, seed=cfg.seed, threads=cfg.threads)
        self.ppo = PPO(
            self.sim.task.privileged_dim, self.sim.task.action_dim, cfg.num_envs, cfg.ppo
        )
        self.bonus = make_bonus(
            cfg.method, explore_context(self.sim), seed=cfg.seed, explorer=cfg.explorer
        )
        if cfg.ppo.adv_norm == "group" and type(self.bonus).rollout_groups is Bonus.rollout_groups:
            if asked_groups:
                self.sim.close()
                raise ValueError(
                    f"--ppo.adv-norm group needs state clusters, which {cfg.method!r} has not "
                    "(contact_explorer and its ablations have them)"
                )
            # The task's default, on a method without clusters: the usual normalisation.
            ppo_cfg = dataclasses.replace(cfg.ppo, adv_norm="batch")
            self.cfg = cfg = dataclasses.replace(cfg, ppo=ppo_cfg)
            self.ppo.cfg = ppo_cfg
        self.step = 0
        self.iteration = 0
        self.evals: list[tuple[int, float]] = []
        self.best = -1.0
        self.wall_before, self._t_start = 0.0, time.perf_counter()
        if cfg.resume:
            self.load(self.ckpt)
            # Fresh episodes after a resume, seeded apart from the ones already played.
            self.sim.close()
            self.sim = BatchedSim(
                cfg.task,
                num_envs=cfg.num_envs,
                seed=cfg.seed + 7919 * self.iteration,
                threads=cfg.threads,
            )

    # ----- checkpoints ------------------------------------------------------------------------
    def state(self) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
        tensors = state_tensors(self.ppo.model, "policy") | state_tensors(self.bonus, "bonus")
        meta: dict[str, Any] = {}
        t, m = optimizer_tensors(self.ppo.optimizer, "opt/ppo")
        tensors |= t
        meta["opt/ppo"] = m
        for name, opt in module_optimizers(self.bonus).items():
            t, m = optimizer_tensors(opt, f"opt/bonus/{name}")
            tensors |= t
            meta[f"opt/bonus/{name}"] = m
        tensors["rng/torch"] = torch.get_rng_state()
        meta.update(
            task=self.cfg.task,
            method=self.cfg.method,
            obs_dim=self.ppo.model.obs_dim,
            action_dim=self.ppo.model.action_dim,
            hidden=list(self.cfg.ppo.hidden),
            std=self.ppo.cfg.std,
            step=self.step,
            iteration=self.iteration,
            lr=self.ppo.lr,
            evals=self.evals,
            best=self.best,
            wall_s=self.wall_s,
        )
        return tensors, meta

    @property
    def wall_s(self) -> float:
        """Seconds of training so far, summed over the processes a resumed run ran in."""
        return self.wall_before + time.perf_counter() - self._t_start

    def save(self, path: Path, policy_only: bool = False) -> None:
        tensors, meta = self.state()
        if policy_only:  # no optimiser, bonus or RNG state: a policy to run, not to resume
            tensors = {k: v for k, v in tensors.items() if k.startswith("policy/")}
            meta = {k: v for k, v in meta.items() if not k.startswith("opt/")}
        save_checkpoint(path, tensors, meta)

    def load(self, path: Path) -> None:
        tensors, meta = load_checkpoint(path)
        for key, want in (("task", self.cfg.task), ("method", self.cfg.method)):
            if meta.get(key) != want:
                raise CheckpointError(f"{path} is a {key} {meta.get(key)!r} run, not {want!r}")
        load_state(self.ppo.model, tensors, "policy")
        load_state(self.bonus, tensors, "bonus")
        load_optimizer(self.ppo.optimizer, tensors, meta["opt/ppo"], "opt/ppo")
        for name, opt in module_optimizers(self.bonus).items():
            load_optimizer(opt, tensors, meta[f"opt/bonus/{name}"], f"opt/bonus/{name}")
        torch.set_rng_state(tensors["rng/torch"])
        self.step, self.iteration = int(meta["step"]), int(meta["iteration"])
        self.ppo.lr = float(meta["lr"])
        self.evals = [(int(s), float(sr)) for s, sr in meta["evals"]]
        self.best = float(meta["best"])
        self.wall_before = float(meta.get("wall_s", 0.0))  # runs before this process

    def plot_coverage(self, records: list[dict]) -> Path | None:
        """coverage.png in the run folder: the explorer's counter on the object's surface for
        its most visited clusters, per finger, with cluster use and contact rates over
        training (ContactExplorer and its ablations; other methods have no counter)."""
        from pipeline.sim.robot import FINGERS
        from pipeline.teacher.coverage_plot import plot_coverage
        from pipeline.teacher.explorer import ContactExplorer

        if not isinstance(self.bonus, ContactExplorer):
            return None
        counts = self.bonus.counts

        n_f = counts.shape[1]
        names = list(FINGERS) if n_f == len(FINGERS) else None
        return plot_coverage(
            counts,
            self.sim.surface_layout,  # every target part's points, placed as built
            self.sim.surface_regions,
            records,
            self.dir / "coverage.png",
            f"{self.cfg.task} / {self.cfg.method}: coverage at step {self.step:,}",
            finger_names=names,
        )

    # ----- training ---------------------------------------------------------------------------
    def rollout(self, obs: torch.Tensor, tally: dict) -> torch.Tensor:
        """Fill the PPO buffer; returns the observation after the last step.

        The bonus is computed once for the whole rollout (`compute_rollout`, batched over its
        steps): PPO only needs the rewards at the update, and one batch of T x N costs far
        less than T batches of N on a CPU.
        """
        ppo, w, gamma = self.ppo, self.cfg.bonus_weight, self.cfg.ppo.gamma
        explores = []
        for _ in range(self.cfg.ppo.rollout_steps):
            action, logp, value, mu, log_std = ppo.act(obs)
            res = self.sim.step(action.clamp(-1.0, 1.0))
            done = res.terminated | res.truncated
            reward = res.reward
            if self.cfg.ppo.bootstrap_truncated:
                reward = reward + gamma * value * (res.truncated & ~res.terminated)
            ppo.buffer.add(obs, action, logp, value, reward, done, mu, log_std)
            ppo.episodes_ended(done)
            explores.append(explore_rows(res.explore))
            tally["ep_return"] += res.reward
            if done.any():
                tally["recent"].extend(
                    zip(res.success[done].tolist(), tally["ep_return"][done].tolist(), strict=True)
                )
                tally["ep_return"][done] = 0.0
            tally["steps"] += 1
            tally["unstable"] += res.info["unstable_resets"]
            # The task's raw reward terms (in-hand: the rotation error), per copy-step: summed
            # as tensors, turned into floats once per iteration (at the log).
            tt = tally["task_terms"]
            for k, v in res.reward_terms.items():
                tt[k] = tt.get(k, 0.0) + v.float().mean()
            obs = res.privileged
        buf = ppo.buffer  # the rollout's observations, actions (as sent: clamped) and dones
        bonus, terms = self.bonus.compute_rollout(
            explores, buf.dones.bool(), buf.obs, buf.actions.clamp(-1.0, 1.0)
        )
        buf.rewards += w * bonus
        if not torch.isfinite(buf.rewards).all():
            raise FloatingPointError(
                f"non-finite reward in the rollout ending at step {self.step} (bonus "
                f"{self.cfg.method}); the last checkpoint {self.ckpt} is intact"
            )
        tally["bonus"] += float(bonus.mean(1).sum())
        # The hand's contact with the object, for every method (the bonus logs its own, when it
        # has one): any keypoint pressing on it with the task's contact force.
        force = torch.stack([e["keypoint_force"] for e in explores])  # (T, N, L)
        touching = (force > self.sim.cfg.contact_force).any(-1).float()
        tally["contact"] += float(touching.mean(1).sum())
        for k, v in terms.items():
            tally["terms"][k] = tally["terms"].get(k, 0.0) + float(v.float().mean(1).sum())
        return obs

    def run(self) -> dict[str, Any]:
        cfg = self.cfg
        self.dir.mkdir(parents=True, exist_ok=True)
        (self.dir / "config.json").write_text(json.dumps(_jsonable(cfg), indent=2))
        log = _Log(self.dir, self.step if cfg.resume else None)
        per_iter = cfg.num_envs * cfg.ppo.rollout_steps
        eval_every = cfg.eval_every or max(per_iter, cfg.total_steps // 20)
        next_eval = (self.step // eval_every + 1) * eval_every if self.step else 0
        bar = None
        if cfg.progress:
            from tqdm import tqdm

            bar = tqdm(total=cfg.total_steps, initial=self.step, unit="step", dynamic_ncols=True)
        obs = self.sim.reset().privileged
        if cfg.stagger_starts:
            # Seeded apart per (re)start, like the fresh episodes of a resume.
            stagger_episodes(
                self.sim, torch.Generator().manual_seed(cfg.seed + 7919 * self.iteration)
            )
        tally = {"ep_return": torch.zeros(cfg.num_envs), "recent": deque(maxlen=RECENT)}
        tally |= _per_iteration_tally()
        self._t_start = time.perf_counter()
        last_ckpt, sr = time.perf_counter(), float("nan")
        # Torch threads for everything (policy, PPO, the bonus and its hash training): with
        # OpenMP's short spin (see `pipeline/__init__.py`) two threads beat one (retrieval,
        # N=64: bonus 1.5 against 1.9 ms per step); without any spin they lost (2.7 ms).
        torch.set_num_threads(max(1, cfg.threads))

        def maybe_evaluate(rec: dict) -> None:
            nonlocal next_eval
            if self.step >= next_eval or self.step >= cfg.total_steps:
                ev = evaluate(
                    self.ppo.model, cfg.task, cfg.eval_envs, 10_000 + cfg.seed, cfg.threads
                )
                rec |= ev
                self.evals.append((self.step, ev["eval_success"]))
                if ev["eval_success"] > self.best:
                    self.best = ev["eval_success"]
                    self.save(self.dir / "best.safetensors", policy_only=True)
                while next_eval <= self.step:
                    next_eval += eval_every

        stop = StopRequests()
        stopped_at_target = False
        try:
            stop.__enter__()
            if self.step == 0:  # the untrained policy, as the curves' first point
                rec0: dict[str, Any] = {}
                maybe_evaluate(rec0)
                log.add({"step": 0, "iteration": 0, **rec0})
            while self.step < cfg.total_steps:
                rec: dict[str, Any] = {}
                t0 = time.perf_counter()
                obs = self.rollout(obs, tally)
                groups = self.bonus.rollout_groups()
                t1 = time.perf_counter()
                rec |= {f"ppo/{k}": v for k, v in self.ppo.update(obs, groups).items()}
                rec |= {f"bonus_update/{k}": v for k, v in self.bonus.update().items()}
                t2 = time.perf_counter()
                self.step += per_iter
                self.iteration += 1
                steps = max(tally["steps"], 1)
                # Training figures over the last `RECENT` finished episodes: per iteration only
                # a handful end (or, with synchronised starts, none), far too few to read.
                recent = tally["recent"]
                train_sr = sum(ok for ok, _ in recent) / len(recent) if recent else None
                rec |= {
                    "train_success": train_sr,
                    "episode_return": sum(r for _, r in recent) / len(recent) if recent else None,
                    "bonus/total": tally["bonus"] / steps,
                    "task/contact_rate": tally["contact"] / steps,
                    # Copies reset for unstable physics, per copy-step (see BatchedSim).
                    "sim/unstable_rate": tally["unstable"] / (steps * cfg.num_envs),
                    **{f"bonus/{k}": v / steps for k, v in tally["terms"].items()},
                    **{f"task/{k}": float(v) / steps for k, v in tally["task_terms"].items()},
                    "steps_per_s": per_iter / (t2 - t0),
                    "rollout_s": t1 - t0,
                    "update_s": t2 - t1,
                }
                tally |= _per_iteration_tally()
                maybe_evaluate(rec)
                log.add({"step": self.step, "iteration": self.iteration, **rec})
                if "eval_success" in rec:
                    sr = rec["eval_success"]
                now = time.perf_counter()
                if "eval_success" in rec or now - last_ckpt > cfg.checkpoint_seconds:
                    self.save(self.ckpt)
                    plot_curves(
                        log.records, self.dir / "learning_curve.png", f"{cfg.task} / {cfg.method}"
                    )
                    last_ckpt = now
                if "eval_success" in rec:
                    self.plot_coverage(log.records)
                    if cfg.stop_success is not None and rec["eval_success"] >= cfg.stop_success:
                        stopped_at_target = True
                        break
                if bar is not None:
                    bar.update(per_iter)
                    bar.set_postfix(
                        eval_sr=f"{sr:.2f}",
                        train_sr=f"{train_sr or 0:.2f}",
                        sps=f"{rec['steps_per_s']:.0f}",
                    )
                if stop.signum is not None:  # Ctrl-C / SIGTERM: save, then stop
                    self.save(self.ckpt)
                    plot_curves(
                        log.records, self.dir / "learning_curve.png", f"{cfg.task} / {cfg.method}"
                    )
                    log.close()
                    raise Interrupted(
                        stop.signum,
                        f"{stop.name}: stopped at step {self.step:,}; checkpoint {self.ckpt}; "
                        f"resume with: {resume_command()}",
                    )
        finally:
            stop.__exit__()
            if bar is not None:
                bar.close()
            self.sim.close()
        self.save(self.ckpt)
        plot_curves(log.records, self.dir / "learning_curve.png", f"{cfg.task} / {cfg.method}")
        log.close()
        summary = {
            "task": cfg.task,
            "method": cfg.method,
            "seed": cfg.seed,
            "steps": self.step,
            "wall_s": self.wall_s,
            **paper_figures(self.evals, cfg.total_steps),
            "stopped_at_success": stopped_at_target,
            "evals": self.evals,
        }
        tmp = self.dir / "summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2))
        tmp.replace(self.dir / "summary.json")
        return summary


def run_teacher(cfg: TeacherConfig) -> dict[str, Any]:
    """Train, then print the one-line summary and the output paths."""
    summary = TeacherRun(cfg).run()
    d = cfg.run_dir()

    def pct(x):
        return "n/a" if x is None else f"{100 * x:.0f}%"

    reach = summary["steps_to_70pct"]
    stopped = summary["stopped_at_success"]
    print(
        f"{cfg.task}/{cfg.method} seed {cfg.seed}: best success {pct(summary['best_success'])}, "
        f"at 40% of training {pct(summary['success_at_40pct'])}, steps to 70% "
        f"{'not reached' if reach is None else f'{reach:,}'} ({summary['steps']:,} steps in "
        f"{summary['wall_s']:.0f} s{'; stopped at --stop-success' if stopped else ''})"
    )
    print(f"  checkpoint  {d / 'last.safetensors'}  (best: {d / 'best.safetensors'})")
    print(f"  metrics     {d / 'metrics.jsonl'}  (TensorBoard: {d / 'tb'})")
    print(f"  curve       {d / 'learning_curve.png'}")
    if (d / "coverage.png").exists():
        print(f"  coverage    {d / 'coverage.png'}  (the explorer's counter on the object)")
    return summary


def load_teacher(path: Path, task: str | None = None):
    """(ActorCritic in eval mode, checkpoint metadata) from a teacher checkpoint.

    Refuses, with a message that says why, a checkpoint of another task or one whose
    observation or action size does not match the task's.
    """
    from pipeline.sim.tasks import make_task
    from pipeline.teacher.ppo import ActorCritic

    tensors, meta = load_checkpoint(path)
    for key in ("task", "obs_dim", "action_dim", "hidden"):
        if key not in meta:
            raise CheckpointError(f"{path} is not a teacher checkpoint (no {key!r} in it)")
    if task is not None and meta["task"] != task:
        raise CheckpointError(f"{path} is a {meta['task']!r} teacher, not a {task!r} one")
    t = make_task(meta["task"])
    if (meta["obs_dim"], meta["action_dim"]) != (t.privileged_dim, t.action_dim):
        raise CheckpointError(
            f"{path} expects {meta['obs_dim']} observation and {meta['action_dim']} action "
            f"features, but task {meta['task']!r} now has {t.privileged_dim} and "
            f"{t.action_dim}: the observation layout changed since it was trained; retrain it"
        )
    # Checkpoints from before the state-dependent std have one shared std.
    ppo_cfg = PPOConfig(hidden=tuple(meta["hidden"]), std=meta.get("std", "shared"))
    model = ActorCritic(meta["obs_dim"], meta["action_dim"], ppo_cfg)
    load_state(model, tensors, "policy")
    return model.eval(), meta


def latest_teacher(task: str, root: Path = Path("data/teachers")) -> Path:
    """The newest teacher checkpoint of `task` under `root` (best, else last)."""
    found = []
    for run in Path(root).glob(f"{task_folder(task)}/*/seed*"):
        for name in ("best.safetensors", "last.safetensors"):
            if (run / name).is_file():
                found.append(run / name)
                break
    if not found:
        raise CheckpointError(
            f"no teacher for {task!r} under {root}; train one with `pipeline teacher --task "
            f"{task}` or pass --teacher PATH"
        )
    return max(found, key=lambda p: p.stat().st_mtime)
