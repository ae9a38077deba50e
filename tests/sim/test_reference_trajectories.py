"""Every step output along a scripted, contact-making trajectory matches the stored one.

A failure means a change altered what the simulation, the reads or the bonus return. If that
was the point of the change, record the references again (`python -m pipeline.sim.reference`)
in the same commit and say why; if not, it is a regression (Box Push's silent change of
behaviour between 2116b2b and ebe2419 is what this guards against).
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.sim.reference import DEFAULT_DIR, STEPS, compare, record


@pytest.mark.parametrize("task", sorted(STEPS))
def test_step_outputs_match_the_reference_trajectory(task):
    path = DEFAULT_DIR / f"{task}.npz"
    with np.load(path) as f:
        ref = {k: f[k] for k in f.files}
    new = record(task)
    # The trajectory makes contact: forces, contact reads and the bonus's contact terms move.
    assert new["explore/keypoint_force"].max() > 0.01
    problems = compare(ref, new)
    assert not problems, "\n".join(problems)


def test_compare_reports_where_a_trajectory_departs():
    ref = {"a": np.zeros((5, 2)), "b": np.ones((5, 2, 3))}
    new = {"a": np.zeros((5, 2)), "b": np.ones((5, 2, 3))}
    assert compare(ref, new) == []
    new["b"][3, 1, 2] += 1e-2
    new["c"] = np.zeros(1)
    problems = compare(ref, new)
    assert any(p.startswith("b: differs from step 3") for p in problems)
    assert any(p.startswith("c: only in the new run") for p in problems)
