"""The safety layer never lets a joint, step or workspace limit through."""

from __future__ import annotations

import pipeline  # noqa: F401  (first: sets OpenMP env vars before anything loads torch)

# isort: split
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.deploy.robot import ActionConverter
from pipeline.deploy.safety import SafetyConfig, SafetyLayer, box_distance
from pipeline.sim.tasks import make_task

CFG = SafetyConfig(
    joint_margin=0.02,
    max_arm_step=0.1,
    max_hand_step=0.15,
    workspace_low=(0.25, -0.35, 0.2),
    workspace_high=(0.75, 0.35, 0.6),
)
EPS = 1e-9


@pytest.fixture(scope="module")
def kin():
    """The singulation robot's joint limits and flange kinematics."""
    conv = ActionConverter(make_task("singulation"))
    return conv.joint_low, conv.joint_high, conv.flange_position


@pytest.fixture(scope="module")
def start_q():
    """(7,) arm joints of the singulation start pose (flange inside the test box)."""
    return make_task("singulation")._start_q.copy()


def layer(kin) -> SafetyLayer:
    low, high, fk = kin
    return SafetyLayer(CFG, low, high, fk)


def fraction_vectors(n: int):
    return st.lists(st.floats(0.0, 1.0), min_size=n, max_size=n).map(np.array)


# Targets anywhere: inside, far outside, NaN and infinities.
wild = st.one_of(
    st.floats(-10.0, 10.0),
    st.sampled_from([np.nan, np.inf, -np.inf, 1e9, -1e9]),
)
wild_vectors = st.lists(wild, min_size=23, max_size=23).map(np.array)


def check(safe, ref, low, high, fk, lo_box, hi_box) -> None:
    out = safe.targets
    assert out.shape == (23,) and np.all(np.isfinite(out))
    assert np.all(out >= low + CFG.joint_margin - EPS) and np.all(
        out <= high - CFG.joint_margin + EPS
    )
    step = np.abs(out - ref)
    assert np.all(step[:7] <= CFG.max_arm_step + EPS) and np.all(
        step[7:] <= CFG.max_hand_step + EPS
    )
    d_ref = box_distance(fk(ref[:7]), lo_box, hi_box)
    assert box_distance(fk(out[:7]), lo_box, hi_box) <= d_ref + EPS


@settings(
    max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(fraction_vectors(23), wild_vectors, wild_vectors)
def test_no_limit_gets_through(kin, where, first, second):
    """Random measured states inside the joint ranges, random (even absurd) targets, twice:
    the first call steps from the measured joints, the second from the first's output."""
    low, high, fk = kin
    lo_box, hi_box = np.array(CFG.workspace_low), np.array(CFG.workspace_high)
    measured = low + where * (high - low)
    sl = layer(kin)
    safe1 = sl(first, measured)
    check(
        safe1,
        np.clip(measured, low + CFG.joint_margin, high - CFG.joint_margin),
        low,
        high,
        fk,
        lo_box,
        hi_box,
    )
    safe2 = sl(second, measured)
    check(safe2, safe1.targets, low, high, fk, lo_box, hi_box)
    if not np.all(np.isfinite(second)):
        assert "nonfinite" in safe2.limited


@settings(
    max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(fraction_vectors(7), st.lists(st.floats(-0.05, 0.05), min_size=7, max_size=7).map(np.array))
def test_small_steps_inside_the_workspace_pass_unchanged(kin, start_q, where, delta):
    """The layer is transparent for ordinary commands (replays stay exact)."""
    fk = kin[2]
    lo_box, hi_box = np.array(CFG.workspace_low), np.array(CFG.workspace_high)
    q = np.zeros(23)
    q[:7] = start_q + (where - 0.5) * 0.3  # around the task's start pose
    target = q.copy()
    target[:7] += delta
    inside = box_distance(fk(target[:7]), lo_box, hi_box) == 0
    safe = layer(kin)(target, q)
    if inside and box_distance(fk(q[:7]), lo_box, hi_box) == 0:
        assert safe.limited == ()
        np.testing.assert_array_equal(safe.targets, target)


def test_a_step_out_of_the_workspace_is_cut_at_its_edge(kin, start_q):
    low, high, fk = kin
    conv = ActionConverter(make_task("singulation"))
    q = np.zeros(23)
    q[:7] = start_q  # flange at the task's start, inside the box
    assert box_distance(fk(q[:7]), np.array(CFG.workspace_low), np.array(CFG.workspace_high)) == 0
    # Walk the flange straight up with the IK until it leaves the box (z > 0.6).
    target = q.copy()
    pos, mat = conv.flange_pose(q[:7])
    target[:7], _ = conv_solve(conv, q[:7], pos + np.array([0, 0, 0.3]), mat)
    sl = SafetyLayer(
        SafetyConfig(
            max_arm_step=3.0, workspace_high=CFG.workspace_high, workspace_low=CFG.workspace_low
        ),
        low,
        high,
        fk,
    )
    safe = sl(target, q)
    assert "workspace" in safe.limited
    z = fk(safe.targets[:7])[2]
    assert z <= CFG.workspace_high[2] + EPS and z > CFG.workspace_high[2] - 0.01


def conv_solve(conv: ActionConverter, q, pos, mat):
    from pipeline.sim.ik import DiffIK

    return DiffIK(conv.model, conv.index).solve(q, pos, mat)


def test_bad_configs_are_refused(kin):
    low, high, fk = kin
    with pytest.raises(ValueError, match="workspace"):
        SafetyConfig(workspace_low=(0, 0, 1), workspace_high=(1, 1, 0))
    with pytest.raises(ValueError, match="max_arm_step"):
        SafetyConfig(max_arm_step=0.0)
    with pytest.raises(ValueError, match="wider than joints"):
        SafetyLayer(SafetyConfig(joint_margin=10.0), low, high, fk)
    with pytest.raises(ValueError, match=r"\(23,\)"):
        layer(kin)(np.zeros(22), np.zeros(23))
