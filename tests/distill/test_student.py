"""The PointNet student and `pipeline distill`: learning, invariance, checkpoints, bad input."""

import json

import numpy as np
import pytest
import torch

from pipeline.cli import main
from pipeline.distill.dataset import DatasetError, DatasetSpec, EpisodeWriter, load_dataset
from pipeline.distill.student import (
    ObservationHistory,
    PointNetEncoder,
    Student,
    load_student,
    save_student,
)
from pipeline.distill.train import DistillConfig, check_features, dataset_task, train_student


def test_encoder_ignores_the_order_of_points():
    torch.manual_seed(0)
    enc = PointNetEncoder((16, 32))
    pts = torch.rand(3, 2, 100, 4)
    perm = torch.randperm(100)
    assert torch.allclose(enc(pts), enc(pts[:, :, perm]), atol=1e-6)


def test_checkpoint_round_trips_to_identical_actions(tmp_path):
    torch.manual_seed(0)
    model = Student()
    model.set_normalization(
        {"xyz": (torch.rand(3), torch.rand(3) + 0.5), "proprio": (torch.rand(23), torch.ones(23)),
         "action": (torch.zeros(22), torch.full((22,), 0.3))}
    )  # fmt: skip
    save_student(tmp_path / "s.safetensors", model, {"task": "singulation"})
    loaded, meta = load_student(tmp_path / "s.safetensors")
    pts, q = torch.rand(4, 2, 1024, 4), torch.rand(4, 2, 23)
    assert torch.equal(model.eval().act(pts, q), loaded.act(pts, q))
    assert meta["task"] == "singulation"


def test_wrong_observation_shapes_are_refused():
    with pytest.raises(ValueError, match="1024"):
        Student().act(torch.rand(2, 512, 4), torch.rand(2, 23))


def test_history_pads_with_the_first_frame():
    h = ObservationHistory(2)
    p0, _ = h.push(torch.zeros(5, 4), torch.zeros(3))
    assert torch.equal(p0[0], p0[1])
    p1, _ = h.push(torch.ones(5, 4), torch.ones(3))
    assert p1[0].sum() == 0 and p1[1].sum() == 20


@pytest.mark.parametrize("encoder", ["torch", "onnx"])
def test_the_deploy_source_reuses_each_frames_features_and_acts_as_the_student(encoder):
    """PolicySource encodes each new frame once (the history's older frame comes from the
    previous tick), with torch or with the in-memory ONNX encoder, and its actions are the
    student's on the whole history."""
    from pipeline.deploy.loop import PolicySource

    torch.manual_seed(0)
    model = Student().eval()
    reference = Student().eval()
    reference.load_state_dict(model.state_dict())
    source = PolicySource(model, encoder=encoder)
    assert source.encoder == encoder
    encoded = []
    encode = source._encode
    source._encode = lambda p: encoded.append(p.shape) or encode(p)
    history = ObservationHistory(2)
    clouds = [torch.rand(1024, 4) for _ in range(4)]
    clouds.insert(2, clouds[1].clone())  # a repeated frame (a camera that did not update)
    for k, cloud in enumerate(clouds):
        if k == 4:  # a new episode
            history.reset()
            source.reset()
        pts, q = history.push(cloud, torch.rand(23))
        want = reference.act(pts, q).numpy()
        got = source.act(k, pts, q)
        assert got.shape == (22,) and abs(got - want).max() < 1e-5
    # First frame once (it fills both slots), then one per tick, none for the repeat, and
    # after the reset the new first frame once.
    assert encoded == [(1024, 4)] * 4


@pytest.mark.parametrize("encoder", ["torch", "onnx"])
def test_frames_encoded_ahead_are_used_and_give_the_same_actions(encoder):
    """`precompute` (the deploy loop's polling thread, on a prebuilt cloud) encodes a cloud
    before the tick: the tick then encodes nothing, finds it by its values (the history holds
    another tensor of the same cloud) and acts exactly as without it."""
    from pipeline.deploy.loop import AHEAD, PolicySource

    torch.manual_seed(1)
    model = Student().eval()
    ahead, plain = PolicySource(model, encoder=encoder), PolicySource(model, encoder=encoder)
    encoded = []
    encode = ahead._encode
    ahead._encode = lambda p: encoded.append(1) or encode(p)
    h1, h2 = ObservationHistory(2), ObservationHistory(2)
    clouds = [torch.rand(1024, 4).numpy() for _ in range(3)]
    for k, cloud in enumerate(clouds):
        q = torch.rand(23)
        ahead.precompute(cloud.copy())  # (another array of the same values)
        n = len(encoded)
        got = ahead.act(k, *h1.push(cloud, q))
        assert len(encoded) == n and ahead.used_ahead  # nothing encoded in the tick
        want = plain.act(k, *h2.push(cloud, q))
        assert not plain.used_ahead and np.array_equal(got, want)
    # A cloud it did not see ahead is encoded in the tick; the cache keeps the newest few.
    for _ in range(AHEAD + 2):
        ahead.precompute(torch.rand(1024, 4).numpy())
    assert len(ahead._ahead) == AHEAD
    n = len(encoded)
    ahead.act(3, *h1.push(torch.rand(1024, 4), torch.rand(23)))
    assert len(encoded) == n + 1 and not ahead.used_ahead
    ahead.reset()
    assert not ahead._ahead


def test_overfitting_a_tiny_dataset_cuts_the_loss_tenfold(tiny_dataset, tmp_path):
    cfg = DistillConfig(
        dataset=tiny_dataset, out=tmp_path / "s", epochs=40, batch_size=8, lr=3e-3,
        jitter=0.0, drop=0.0, rigid_deg=0.0, rigid_m=0.0, eval_episodes=0, progress=False,
        val_fraction=0.25,
    )  # fmt: skip
    summary = train_student(cfg)
    assert summary["last"]["train_l1"] < summary["first"]["train_l1"] / 10
    for name in ("student.safetensors", "last.safetensors", "loss_curve.png", "metrics.jsonl"):
        assert (tmp_path / "s" / name).is_file()


def test_a_dataset_of_other_shapes_is_refused(tmp_path):
    spec = DatasetSpec(num_points=256, state_dim=23, privileged_dim=4, action_dim=22)
    w = EpisodeWriter(tmp_path / "odd", "local/odd", spec, fps=10, task="t", meta={"task": "t"})
    n = 3
    w.add_episode(
        {
            k: torch.zeros(n, *f["shape"]).numpy().astype(f["dtype"])
            for k, f in spec.features().items()
        }
    )
    w.flush()
    with pytest.raises(DatasetError, match=r"observation\.point_cloud has shape"):
        check_features(load_dataset(tmp_path / "odd"), Student().cfg)


def test_cli_distill_runs_end_to_end(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "student"
    main(
        [
            "distill", "--dataset", str(tiny_dataset), "--out", str(out), "--epochs", "1",
            "--eval-episodes", "2", "--eval-envs", "2", "--no-progress", "--threads", "1",
        ]
    )  # fmt: skip
    assert (out / "student.safetensors").is_file()
    ev = json.loads((out / "eval.json").read_text())
    assert ev["episodes"] == 2 and 0.0 <= ev["student_success"] <= 1.0
    printed = capsys.readouterr().out
    assert "closed loop" in printed and str(out / "student.safetensors") in printed
    # --eval-only reuses the trained student.
    main(
        [
            "distill", "--dataset", str(tiny_dataset), "--out", str(out), "--eval-only",
            "--eval-episodes", "2", "--eval-envs", "2", "--no-progress", "--threads", "1",
        ]
    )  # fmt: skip
    # A given student and teacher need no dataset: the task is the student's.
    _, teacher = dataset_task(tiny_dataset)
    args = ["distill", "--eval-only", "--student", str(out / "student.safetensors"),
            "--out", str(tmp_path / "ev"), "--eval-episodes", "2", "--eval-envs", "2",
            "--no-progress", "--threads", "1"]  # fmt: skip
    with pytest.raises(ValueError, match="needs --teacher"):
        main(args)
    main([*args, "--teacher", str(teacher)])
    again = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert again["student_success"] == ev["student_success"]
    assert again["teacher_success"] == ev["teacher_success"]


def test_dagger_round_labels_student_rollouts_and_retrains(tiny_dataset, tmp_path, capsys):
    from pipeline.distill.train import run_distill

    out = tmp_path / "student"
    cfg = DistillConfig(
        dataset=tiny_dataset, out=out, epochs=1, dagger_rounds=1, dagger_episodes=2,
        dagger_epochs=1, eval_envs=2, eval_episodes=0, progress=False, threads=1,
    )  # fmt: skip
    summary = run_distill(cfg)
    (round1,) = summary["dagger"]
    assert round1["episodes"] == 2 and round1["frames"] > 0
    labelled = load_dataset(out / "dagger" / "round1")
    assert labelled.num_episodes == 2 and labelled.num_frames == round1["frames"]
    assert tuple(labelled[0]["action"].shape) == (22,)
    assert "DAgger round 1" in capsys.readouterr().out


def test_in_memory_frames_match_lerobots_items_with_history(tiny_dataset):
    """The batches distill trains on are LeRobot's own items, history padding included."""
    import numpy as np

    from pipeline.distill.dataset import FrameArrays, load_dataset

    keys = ("observation.point_cloud", "observation.state")
    ds = load_dataset(tiny_dataset, history=2)
    plain = load_dataset(tiny_dataset)
    frames = FrameArrays([plain, plain], (*keys, "action"), 2, history_keys=keys)
    assert len(frames) == 2 * len(ds)
    rows = np.arange(len(ds))
    for source in (0, 1):  # the second copy: offsets into a second dataset
        b = frames.batch(frames.index(np.full(len(ds), source), rows))
        for i in rows:
            item = ds[int(i)]
            for k in (*keys, "action"):
                assert torch.equal(b[k][i], item[k]), (k, int(i))
    first = int(np.flatnonzero(np.asarray(plain.hf_dataset["frame_index"]) == 0)[1])
    b = frames.batch(np.array([first]))  # an episode's first frame stands in for the one before
    assert torch.equal(b["observation.state"][0, 0], b["observation.state"][0, 1])
