"""`pipeline sweep`: a grid of teacher runs scheduled by Ray, on this machine or a cluster.

Every (variant, task, method, seed) of a sweep is one ordinary `pipeline teacher` run (a
subprocess of a Ray task, so its output layout, checkpoints and `--resume` are the runner's
own) under `<out>/[<variant>/]<task>/<method>/seed<k>/`. Re-running a sweep skips the runs
that finished, resumes the ones that did not (killed, or stopped by Ctrl-C) and starts the
rest, so a killed sweep continues where it was. At the end `pipeline report` is made of the
folder.

A sweep is a TOML file (`sweeps/box_push.toml`, `sweeps/paper.toml`), flags, or both (flags
win):

    out = "data/sweeps/box_push"
    tasks = ["box_push"]
    methods = ["contact_explorer", "single_state"]
    seeds = [0, 1, 2, 3, 4, 5, 6, 7]
    [options]                      # `pipeline teacher` flags of every run, without the dashes
    num-envs = 256
    total-steps = 3000000
    [variants.entropy]             # optional: the grid again with these flags, under <out>/entropy
    "ppo.entropy-coef" = 0.01

With no `--address` Ray starts on this machine (nothing to set up); `--address auto` or
`ray://host:10001` joins a running cluster, whose nodes must see `--out` (a shared file
system) and have this package installed. `--cpus-per-run` is what Ray reserves per run and
`--threads` what the run uses, so two runs share a 2-core machine with the defaults (1 and 1).
"""

from __future__ import annotations

import itertools
import json
import os
import shlex
import signal
import subprocess
import sys
import time
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from pipeline.config import check_finite, check_range, check_writable, run_folder, task_folder

DEFAULT_FILE = Path("sweeps/box_push.toml")
# The runner's own flags: a sweep sets them per run, so --set and [options] may not.
RESERVED = {"task", "method", "seed", "out", "resume", "threads", "progress"}


class SweepError(ValueError):
    """A malformed sweep description (the message names the file or flag)."""


@dataclass(frozen=True)
class SweepConfig:
    """Run a grid of teacher runs on Ray; skip finished runs, resume unfinished ones."""

    file: Path | None = None  # TOML sweep; default sweeps/box_push.toml when no grid is given
    tasks: tuple[str, ...] = ()  # override the file's
    methods: tuple[str, ...] = ()
    seeds: tuple[int, ...] = ()
    set: tuple[str, ...] = ()  # extra `pipeline teacher` flags for every run: num-envs=64 ...
    out: Path | None = None  # default: the file's `out`, else data/sweeps/sweep
    address: str | None = None  # a Ray cluster ("auto", "ray://host:10001"); None: local Ray
    cpus_per_run: float = 1.0  # CPUs Ray reserves for each run
    threads: int = 1  # physics and torch threads of each run
    num_cpus: int | None = None  # local Ray only: CPUs it may use (default: all)
    report: bool = True  # write `pipeline report` of the folder at the end
    dry_run: bool = False  # list the runs and what would happen to each; run nothing
    progress: bool = True

    def __post_init__(self) -> None:
        check_finite(self)
        check_range("cpus-per-run", self.cpus_per_run, 0.01, 1024)
        check_range("threads", self.threads, 1, 256)
        if self.num_cpus is not None:
            check_range("num-cpus", self.num_cpus, 1, 4096)


@dataclass(frozen=True, eq=False)
class SweepRun:
    """One teacher run of a sweep."""

    variant: str
    task: str
    method: str
    seed: int
    options: dict[str, Any] = field(default_factory=dict)

    @property
    def label(self) -> str:
        return "/".join(x for x in (self.variant, self.task, self.method) if x) + f"/{self.seed}"


def _flag_value(v: Any) -> list[str]:
    if isinstance(v, bool):
        return []
    if isinstance(v, (list, tuple)):
        return [str(x) for x in v]
    return [str(v)]


def option_flags(options: dict[str, Any]) -> list[str]:
    """{"num-envs": 256, "stagger-starts": False} -> --num-envs 256 --no-stagger-starts."""
    out: list[str] = []
    for k, v in options.items():
        if v is False:
            head, _, tail = k.rpartition(".")
            out.append(f"--{head + '.' if head else ''}no-{tail}")
        else:
            out += [f"--{k}", *_flag_value(v)]
    return out


def _parse_set(items: tuple[str, ...]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SweepError(f"--set {item!r}: expected option=value (e.g. num-envs=256)")
        out[key.strip().lstrip("-")] = value.strip()
    return out


def plan(cfg: SweepConfig) -> tuple[Path, list[SweepRun]]:
    """(out folder, runs) from the file and the flags."""
    spec: dict[str, Any] = {}
    file = cfg.file
    if file is None and not (cfg.tasks and cfg.methods and cfg.seeds):
        file = DEFAULT_FILE
    if file is not None:
        try:
            spec = tomllib.loads(Path(file).read_text())
        except FileNotFoundError:
            raise SweepError(f"no sweep file at {file}") from None
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise SweepError(f"{file}: not a readable TOML sweep ({e})") from e
    known = {"out", "tasks", "methods", "seeds", "options", "variants", "description"}
    unknown = set(spec) - known
    if unknown:
        raise SweepError(f"{file}: unknown keys {sorted(unknown)}; known: {sorted(known)}")
    tasks = list(cfg.tasks or spec.get("tasks", []))
    methods = list(cfg.methods or spec.get("methods", []))
    seeds = [int(s) for s in (cfg.seeds or spec.get("seeds", []))]
    for name, xs in (("tasks", tasks), ("methods", methods), ("seeds", seeds)):
        if not xs:
            raise SweepError(
                f"the sweep has no {name} (give --{name} or a file with {name} = [...])"
            )
    options = {**dict(spec.get("options", {})), **_parse_set(cfg.set)}
    variants = {"": {}} | {str(k): dict(v) for k, v in spec.get("variants", {}).items()}
    for name, opts in [("options", options), *variants.items()]:
        bad = RESERVED & {k.lstrip("-") for k in opts}
        if bad:
            raise SweepError(f"{name or 'options'}: {sorted(bad)} are set per run by the sweep")
    from pipeline.sim.tasks import get_task_class
    from pipeline.teacher.bonuses import METHODS

    for t in tasks:
        get_task_class(t)  # the name and its options
    for m in methods:
        if m not in METHODS:
            raise SweepError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    out = Path(cfg.out or spec.get("out") or "data/sweeps/sweep")
    runs = [
        SweepRun(v, t, m, s, {**options, **vopts})
        for (v, vopts), t, m, s in itertools.product(variants.items(), tasks, methods, seeds)
    ]
    return out, runs


def run_dir(out: Path, run: SweepRun) -> Path:
    """Where `pipeline teacher --out OUT/<variant>` writes the run (`run_folder`)."""
    return run_folder(out / run.variant, run.task, run.method, run.seed)


def state_of(out: Path, run: SweepRun) -> str:
    """'finished', 'unfinished' (a checkpoint to resume) or 'new'."""
    d = run_dir(out, run)
    summary = d / "summary.json"
    if summary.is_file():
        want = run.options.get("total-steps")
        try:
            s = json.loads(summary.read_text())
        except (OSError, ValueError):
            return "unfinished" if (d / "last.safetensors").is_file() else "new"
        if want is None or s.get("stopped_at_success") or int(s["steps"]) >= int(want):
            return "finished"
    return "unfinished" if (d / "last.safetensors").is_file() else "new"


def teacher_command(out: Path, run: SweepRun, threads: int, resume: bool) -> list[str]:
    """The `pipeline teacher` arguments of one run (without the interpreter)."""
    args = ["teacher", "--task", run.task, "--method", run.method, "--seed", str(run.seed),
            "--out", str(out / run.variant if run.variant else out), "--threads", str(threads),
            "--no-progress", *option_flags(run.options)]  # fmt: skip
    return [*args, "--resume"] if resume else args


def _die_with_parent() -> None:  # pragma: no cover - runs in the child before exec
    """The teacher gets SIGTERM (and saves a checkpoint) if its Ray worker dies."""
    try:
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _execute(args: list[str], log: str) -> tuple[int, str]:
    """In a Ray worker: run `pipeline teacher` with its output in `log`; (exit code, tail)."""
    Path(log).parent.mkdir(parents=True, exist_ok=True)
    with open(log, "ab") as f:
        f.write(f"$ pipeline {shlex.join(args)}\n".encode())
        f.flush()
        proc = subprocess.run(
            [sys.executable, "-m", "pipeline.cli", *args], stdout=f, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform == "linux" else None,
        )  # fmt: skip
    lines = Path(log).read_text(errors="replace").splitlines()
    return proc.returncode, "\n".join(lines[-6:])


def _best_so_far(out: Path, runs: list[SweepRun]) -> tuple[float, str] | None:
    best = None
    for r in runs:
        f = run_dir(out, r) / "metrics.jsonl"
        if not f.is_file():
            continue
        for line in f.read_text().splitlines():
            if '"eval_success"' in line:
                sr = float(json.loads(line)["eval_success"])
                if best is None or sr > best[0]:
                    best = (sr, r.label)
    return best


def run_sweep(cfg: SweepConfig) -> dict[str, Any]:
    """Plan, schedule on Ray, wait (with progress), report; prints the summary and paths."""
    out, runs = plan(cfg)
    states = {r: state_of(out, r) for r in runs}
    todo = [r for r in runs if states[r] != "finished"]
    counts = {k: sum(v == k for v in states.values()) for k in ("finished", "unfinished", "new")}
    print(
        f"sweep: {len(runs)} runs under {out}: {counts['finished']} finished (skipped), "
        f"{counts['unfinished']} to resume, {counts['new']} to start"
    )
    if cfg.dry_run:
        for r in runs:
            args = teacher_command(out, r, cfg.threads, states[r] == "unfinished")
            print(f"  {states[r]:<10} {r.label:<40} pipeline {shlex.join(args)}")
        return {"runs": len(runs), **counts, "out": str(out)}
    check_writable(out)
    failed: dict[str, str] = {}
    t0 = time.perf_counter()
    if todo:
        failed = _schedule(cfg, out, todo, states)
    wall = time.perf_counter() - t0
    summary: dict[str, Any] = {
        "runs": len(runs),
        **counts,
        "failed": sorted(failed),
        "wall_s": wall,
        "out": str(out),
    }
    ok = len(todo) - len(failed)
    print(f"sweep: {ok} of {len(todo)} runs done in {wall / 60:.1f} min, {len(failed)} failed")
    for label, tail in failed.items():
        print(f"  failed {label}:\n    " + tail.replace("\n", "\n    "))
    if cfg.report:
        from pipeline.teacher.report import ReportConfig, run_report

        summary["report"] = run_report(ReportConfig(dir=out))["paths"]
    print(f"  runs     {out}")
    print(f"  logs     {out / 'logs'}")
    return summary


def _schedule(cfg: SweepConfig, out: Path, todo: list[SweepRun], states) -> dict[str, str]:
    """Run `todo` as Ray tasks; returns {label: last log lines} of the runs that failed."""
    import ray

    from pipeline.interrupt import Interrupted

    os.environ.setdefault("RAY_DEDUP_LOGS", "0")
    # Ray runs its workers at nice 15; the teachers are the work here, not background chores
    # (niced, a sweep's runs lose every core to any other process).
    os.environ.setdefault("RAY_worker_niceness", "0")
    init: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False,
                            "configure_logging": False}  # fmt: skip
    if cfg.address is None:
        init["num_cpus"] = cfg.num_cpus or os.cpu_count()
    else:
        init["address"] = cfg.address
    ray.init(**init)
    remote = ray.remote(num_cpus=cfg.cpus_per_run, max_retries=0)(_execute)
    pending: dict[Any, SweepRun] = {}
    logs: dict[SweepRun, Path] = {}
    for r in todo:
        log = out / "logs" / r.variant / task_folder(r.task) / r.method / f"seed{r.seed}.log"
        log.unlink(missing_ok=True)
        logs[r] = log
        args = teacher_command(out, r, cfg.threads, states[r] == "unfinished")
        pending[remote.remote(args, str(log))] = r
    failed: dict[str, str] = {}
    bar = None
    if cfg.progress:
        from tqdm import tqdm

        bar = tqdm(total=len(todo), unit="run", dynamic_ncols=True)
    try:
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1, timeout=10.0)
            for ref in done:
                r = pending.pop(ref)
                try:
                    code, tail = ray.get(ref)
                except Exception as e:  # the worker died (node lost, out of memory)
                    code, tail = -1, f"{type(e).__name__}: {e}"
                if code != 0:
                    failed[r.label] = tail
                    if bar is not None:
                        bar.write(f"failed: {r.label} (exit {code}); log {logs[r]}")
                if bar is not None:
                    bar.update(1)
            if bar is not None:
                running = sum(logs[r].exists() for r in pending.values())
                best = _best_so_far(out, todo)
                bar.set_postfix(
                    running=running, waiting=len(pending) - running, failed=len(failed),
                    best="-" if best is None else f"{100 * best[0]:.0f}% {best[1]}",
                )  # fmt: skip
    except KeyboardInterrupt as e:
        signum = getattr(e, "signum", signal.SIGINT)
        for ref in pending:  # the teachers get SIGTERM with their worker: they checkpoint
            ray.cancel(ref, force=True)
        ray.shutdown()
        raise Interrupted(
            signum,
            f"{signal.Signals(signum).name}: sweep stopped; {len(pending)} runs were not done "
            "(they keep their checkpoints); run the same sweep again to continue",
        ) from None
    finally:
        if bar is not None:
            bar.close()
    ray.shutdown()
    return failed
