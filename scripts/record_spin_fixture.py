"""Record the retrieval state behind tests/sim/test_retrieval.py's spinning-object test.

Runs retrieval's scripted hook-and-lift (32 seeded copies, 1 thread) under the `implicitfast`
integrator and keeps, for each copy reset as unstable, the three control steps before it: the
copy's object mass and inertia (its set-up randomisation), MuJoCo's integration state at the
start of the first step and the actuator targets of each. It stores the first of them that,
replayed on a fresh model (`pipeline.sim.reference.replay_spin`), spins the object up past
300 rad/s (or is flagged by MuJoCo) under `implicitfast` and stays below 60 rad/s under
`implicit`, which also integrates the Coriolis forces' derivative.

    .venv/bin/python scripts/record_spin_fixture.py [--out tests/sim/reference/retrieval_spin.npz]
"""

from __future__ import annotations

import argparse
import collections
from pathlib import Path

import mujoco
import numpy as np

from pipeline.sim.batch import BatchedSim
from pipeline.sim.reference import replay_spin
from pipeline.sim.scripted import HookAndLift

STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("tests/sim/reference/retrieval_spin.npz"))
    ap.add_argument("--num-envs", type=int, default=32)
    ap.add_argument("--max-steps", type=int, default=2000)
    args = ap.parse_args()
    sim = BatchedSim("retrieval:integrator=implicitfast", num_envs=args.num_envs, threads=1)
    history = [collections.deque(maxlen=3) for _ in range(sim.num_envs)]
    events: list[dict[str, np.ndarray]] = []
    step_copy = sim._step_copy
    body = sim.task.target_body

    def recording_step(i: int) -> None:
        m, d = sim.models[i], sim.datas[i]
        state = np.zeros(mujoco.mj_stateSize(m, STATE))
        mujoco.mj_getState(m, d, state, STATE)
        history[i].append((state, sim._ctrl[i].copy()))
        step_copy(i)
        if sim._unstable[i] and len(history[i]) == 3:
            events.append(
                {
                    "mass": m.body_mass[body].copy(),
                    "inertia": m.body_inertia[body].copy(),
                    "states": np.stack([s for s, _ in history[i]]),
                    "ctrls": np.stack([c for _, c in history[i]]),
                }
            )

    sim._step_copy = recording_step
    sim.reset()
    policy = HookAndLift(sim)
    checked = 0
    for _ in range(args.max_steps):
        sim.step(policy())
        for fix in events[checked:]:
            fast, fast_flagged = replay_spin("retrieval:integrator=implicitfast", fix)
            slow, slow_flagged = replay_spin("retrieval:integrator=implicit", fix)
            print(f"event: {1000 * fix['mass']:.1f} g, implicitfast {fast:.0f} rad/s, "
                  f"implicit {slow:.0f} rad/s")  # fmt: skip
            if (fast > 300 or fast_flagged) and slow < 60 and not slow_flagged:
                args.out.parent.mkdir(parents=True, exist_ok=True)
                np.savez_compressed(args.out, **fix)
                print(f"wrote {args.out}")
                return
        checked = len(events)
    raise SystemExit(f"no event reproduced within {args.max_steps} steps")


if __name__ == "__main__":
    main()
