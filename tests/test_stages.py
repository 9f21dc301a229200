"""Stages 1-4 on tiny real recordings: artifacts, metrics, curves, resume, determinism."""

import csv

import pytest
import torch

from steer_torchrl.artifacts import load_network
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.data.recording.reader import read_recordings
from steer_torchrl.data.recording.summary import summarize
from steer_torchrl.models import make_policy_module
from steer_torchrl.session import record
from steer_torchrl.stages import (
    ImitationConfig,
    RewardConfig,
    SafetyConfig,
    TrainConfig,
    UnsupervisedConfig,
    imitation,
    reward_induction,
    safety,
    unsupervised,
)
from steer_torchrl.stages.evaluate import drive_policy
from steer_torchrl.stages.safety import (
    choose_threshold,
    classification_report,
    pre_accident_states,
    prevention_threshold,
    wilson_interval,
)

TINY = dict(epochs=1, batch_size=16, block_len=40)


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    d = tmp_path_factory.mktemp("recs")
    paths = {}
    for kind in ("demos", "reward-labels", "safety"):
        paths[kind] = d / f"{kind}.mcap"
        record(kind, paths[kind], frames=240, seed=1, progress=False)
    return {k: FrameDataset(read_recordings(p)) for k, p in paths.items()}


def _rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_imitation_writes_policy_metrics_and_curve(recordings, tmp_path):
    res = imitation(
        ImitationConfig(train=TrainConfig(**TINY)), recordings["demos"], tmp_path, progress=False
    )
    assert (tmp_path / "policy.pt").exists() and (
        tmp_path / "learning_curve.png"
    ).stat().st_size > 1000
    rows = _rows(tmp_path / "metrics.csv")
    assert [r["epoch"] for r in rows] == ["0"] and {"train_loss", "val_accuracy"} <= set(rows[0])
    assert 0 <= res["accuracy"] <= 1 and res["train_samples"] + res["val_samples"] <= 240
    p, art = load_network(tmp_path / "policy.pt", head="policy")
    assert art["metrics"]["accuracy"] == res["accuracy"]
    runs = drive_policy(make_policy_module(p), seconds=2, seeds=[0], progress=False)
    assert runs[0]["decisions"] == 20


def test_a_stages_threads_are_its_own(recordings, tmp_path):
    # DAgger trains with 1 thread; the stages after it in the same process must not inherit it
    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        imitation(ImitationConfig(train=TrainConfig(**{**TINY, "threads": 1})),
                  recordings["demos"], tmp_path, progress=False)  # fmt: skip
        assert torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_resume_continues_after_the_last_epoch_without_duplicates(recordings, tmp_path):
    cfg = ImitationConfig(train=TrainConfig(**{**TINY, "epochs": 1}))
    imitation(cfg, recordings["demos"], tmp_path, progress=False)
    cfg2 = ImitationConfig(train=TrainConfig(**{**TINY, "epochs": 2}))
    imitation(cfg2, recordings["demos"], tmp_path, progress=False)
    assert [r["epoch"] for r in _rows(tmp_path / "metrics.csv")] == ["0", "1"]
    # Resuming gives what an uninterrupted 2-epoch run gives.
    straight = tmp_path / "straight"
    imitation(cfg2, recordings["demos"], straight, progress=False)
    a, _ = load_network(tmp_path / "policy.pt")
    b, _ = load_network(straight / "policy.pt")
    for (n, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), n


def test_reward_induction_starts_from_p_and_reports_sign_accuracy(recordings, tmp_path):
    imitation(
        ImitationConfig(train=TrainConfig(**TINY)),
        recordings["demos"],
        tmp_path / "il",
        progress=False,
    )
    # a step too small to move a weight (lr must be > 0): R must come out as P's trunk
    cfg = RewardConfig(train=TrainConfig(**{**TINY, "lr": 1e-20}))
    res = reward_induction(
        cfg,
        recordings["reward-labels"],
        tmp_path / "r",
        policy=tmp_path / "il" / "policy.pt",
        progress=False,
    )
    p, _ = load_network(tmp_path / "il" / "policy.pt")
    r, _ = load_network(tmp_path / "r" / "reward.pt", head="reward")
    for name in ("features.conv1.weight", "features.conv4.bias", "fc.weight"):
        assert torch.allclose(p.state_dict()[name], r.state_dict()[name], rtol=0, atol=1e-12)
    assert res["initialised_from_policy"] and 0 <= res["accuracy"] <= 1
    small = reward_induction(
        RewardConfig(train=TrainConfig(**TINY), data_fraction=0.2),
        recordings["reward-labels"],
        tmp_path / "r20",
        progress=False,
    )
    assert small["train_samples"] < res["train_samples"]


def test_safety_threshold_reaches_the_unsafe_recall(recordings, tmp_path):
    res = safety(
        SafetyConfig(train=TrainConfig(**TINY), unsafe_recall=0.9),
        recordings["safety"],
        tmp_path,
        progress=False,
    )
    s, art = load_network(tmp_path / "safety.pt", head="safety")
    assert art["extra"]["threshold"] == res["threshold"]
    for key in (
        "test_accuracy",
        "test_unsafe_precision",
        "test_unsafe_recall",
        "test_accuracy_ci95_low",
    ):
        assert 0 <= res[key] <= 1
    assert res["test_accuracy_ci95_low"] <= res["test_accuracy"] <= res["test_accuracy_ci95_high"]


def test_safety_lookahead_trains_on_the_labels_ahead(recordings, tmp_path):
    data = recordings["safety"]
    before = data.meta["label"].clone()
    unsafe = float((before[data.meta["has_label"]] < 0).float().mean())
    assert 0 < unsafe < 1  # the safety driver leaves the road and comes back
    res = safety(SafetyConfig(train=TrainConfig(**TINY), lookahead=5), data, tmp_path / "la",
                 progress=False)  # fmt: skip
    assert torch.equal(data.meta["label"], before)  # the caller's labels are untouched
    base = safety(SafetyConfig(train=TrainConfig(**TINY)), data, tmp_path / "base", progress=False)
    # more of the training states are unsafe: each leaving of the road reaches 5 decisions back
    assert res["train_fraction_pos"] < base["train_fraction_pos"]


def test_safety_prevention_threshold_caps_false_takeovers(tmp_path):
    # longer than the module's recordings, so that both halves of validation see the car
    # about to leave the road (blocks of 10: the threshold's half and the report's alternate)
    record("safety", tmp_path / "safety.mcap", frames=720, seed=1, progress=False)
    data = FrameDataset(read_recordings(tmp_path / "safety.mcap"))
    m = data.meta
    pre = pre_accident_states(m["label"], m["has_label"], m["episode"], 5)
    assert pre.any()  # the safety driver's recording leaves the road from safe driving
    tiny = TrainConfig(**{**TINY, "block_len": 10})
    runs = {
        cap: safety(
            SafetyConfig(
                train=tiny, threshold_rule="prevention", false_takeover_cap=cap, unsafe_recall=0.95
            ),
            data,
            tmp_path / f"cap{cap}",
            progress=False,
        )  # fmt: skip
        for cap in (0.0, 1.0)
    }
    base = safety(SafetyConfig(train=tiny), data, tmp_path / "base", progress=False)
    for res in runs.values():
        assert res["threshold_rule"] == "prevention" and res["test_pre_accident_states"] > 0
    # the same seed, the same S: only the threshold differs. This tiny S scores some safe
    # driving below most pre-accident states, so that the cap lowers the threshold
    assert runs[0.0]["loss"] == runs[1.0]["loss"] == base["loss"]
    assert runs[0.0]["threshold"] < runs[1.0]["threshold"]
    assert runs[0.0]["test_false_takeovers"] < runs[1.0]["test_false_takeovers"]
    assert runs[0.0]["test_pre_accident_recall"] <= runs[1.0]["test_pre_accident_recall"]
    # every rule reports both figures; the paper's rule is the default
    assert base["threshold_rule"] == "unsafe" and 0 <= base["test_false_takeovers"] <= 1
    with pytest.raises(ValueError, match="stage.safety_threshold_rule must be one of"):
        SafetyConfig(threshold_rule="early")


def test_prevention_threshold_rule():
    label = torch.tensor([1, 1, 1, 1, -1, -1, 1, 1, 1, -1])
    episode = torch.tensor([0, 0, 0, 0, 0, 0, 0, 1, 1, 1])
    has = torch.ones(10, dtype=torch.bool)
    pre = pre_accident_states(label, has, episode, 2)
    # the two safe states before each unsafe one, not the unsafe ones, not across episodes
    assert pre.int().tolist() == [0, 0, 1, 1, 0, 0, 0, 1, 1, 0]
    safe = has & (label > 0) & ~pre
    scores = torch.tensor([0.9, 0.2, -0.1, -0.3, -0.8, -0.9, 0.7, 0.5, -0.2, -0.7])
    t = prevention_threshold(scores, pre, safe, recall=1.0, cap=0.5)
    assert (scores[pre] < t).all()  # every pre-accident state warned: the cap allows it
    t = prevention_threshold(scores, pre, safe, recall=1.0, cap=0.0)
    assert not (scores[safe] < t).any()  # no false takeover: the cap wins over the recall
    assert (scores[pre] < t).sum() == 3  # 0.5 (a pre-accident state) is above safe driving's 0.2
    # no pre-accident state: the cap alone, and without a cap the threshold takes over always
    none = torch.zeros(10, dtype=torch.bool)
    assert prevention_threshold(scores, none, safe, 1.0, 0.0) == pytest.approx(0.2)
    assert prevention_threshold(scores, none, safe, 1.0, 1.0) > 1.0


def test_threshold_and_interval_rules():
    scores = torch.tensor([-0.9, -0.5, -0.2, 0.1, 0.3, 0.8, 0.9])
    labels = torch.tensor([-1, -1, -1, -1, 1, 1, 1])
    t = choose_threshold(scores, labels, recall=0.75)
    assert -0.2 < t < 0.1  # 3 of the 4 unsafe states below it
    rep = classification_report(scores, labels, t)
    assert rep["unsafe_recall"] == 0.75 and rep["unsafe_precision"] == 1.0
    lo, hi = wilson_interval(90, 100)
    assert lo == pytest.approx(0.8256, abs=1e-3) and hi == pytest.approx(0.9448, abs=1e-3)


def test_unsupervised_encoder_initialises_imitation(recordings, tmp_path):
    res = unsupervised(
        UnsupervisedConfig(train=TrainConfig(**{**TINY, "select": "neg_loss"})),
        recordings["safety"],
        tmp_path / "u",
        progress=False,
    )
    assert res["val_reconstruction_mse"] > 0
    il = imitation(
        ImitationConfig(train=TrainConfig(**{**TINY, "lr": 1e-20})),  # no weight moves
        recordings["demos"],
        tmp_path / "il",
        encoder=tmp_path / "u" / "encoder.pt",
        progress=False,
    )
    enc, _ = load_network(tmp_path / "u" / "encoder.pt")
    p, _ = load_network(tmp_path / "il" / "policy.pt")
    assert il["initialised_from_encoder"]
    assert torch.allclose(
        enc.state_dict()["features.conv1.weight"],
        p.state_dict()["features.conv1.weight"],
        rtol=0,
        atol=1e-12,
    )


def test_missing_artifact_is_a_clear_error(recordings, tmp_path):
    from steer_torchrl.checkpoint import ArtifactError

    with pytest.raises(ArtifactError, match="not found"):
        reward_induction(
            RewardConfig(train=TrainConfig(**TINY)),
            recordings["reward-labels"],
            tmp_path,
            policy=tmp_path / "nope.pt",
            progress=False,
        )
    (tmp_path / "bad.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ArtifactError, match="cannot read"):
        load_network(tmp_path / "bad.pt")


def test_corrections_join_the_demonstrations_without_moving_their_split(recordings, tmp_path):
    from steer_torchrl.stages.fit import split

    demos, extra = recordings["demos"], recordings["safety"]
    both = FrameDataset.concat([demos, extra])
    n = len(demos)
    assert len(both) == n + len(extra)
    assert both.meta["recording"].unique().tolist() == [0, 1]
    head = torch.arange(n)
    assert torch.equal(both.batch(head)["observation"], demos.batch(head)["observation"])
    assert torch.equal(both.prev[n:] - n, extra.prev)
    cfg = TrainConfig(**TINY)
    train, val = split(both, cfg)
    d_train, d_val = split(demos, cfg)
    assert torch.equal(train[train < n], d_train) and torch.equal(val[val < n], d_val)
    assert (val >= n).any() and (train >= n).any()  # the new recording is split too


def test_imitation_can_start_from_a_previous_policy(recordings, tmp_path):
    cfg = ImitationConfig(train=TrainConfig(**TINY))
    first = imitation(cfg, recordings["demos"], tmp_path / "a", progress=False)
    frozen = ImitationConfig(train=TrainConfig(**{**TINY, "lr": 1e-20}))  # no weight moves
    res = imitation(
        frozen, recordings["demos"], tmp_path / "b", progress=False, init=first["artifact"]
    )
    assert res["initialised_from_policy"]
    a, _ = load_network(first["artifact"])
    b, _ = load_network(res["artifact"])
    for (n, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.allclose(x.float(), y.float(), rtol=0, atol=1e-12), n  # the start comes out


def test_dagger_round_records_corrections_and_retrains_p(recordings, tmp_path):
    from steer_torchrl.stages.dagger import DAggerConfig, dagger

    first = imitation(
        ImitationConfig(train=TrainConfig(**TINY)), recordings["demos"], tmp_path / "p0",
        progress=False,
    )  # fmt: skip
    cfg = DAggerConfig(
        rounds=1,
        frames=60,
        imitation=ImitationConfig(train=TrainConfig(**TINY)),
        eval_runs=1,
        eval_seconds=2.0,
    )
    res = dagger(cfg, recordings["demos"], first["artifact"], tmp_path / "dagger", progress=False)
    (row,) = res["rounds"]
    assert row["corrections"] == 60 and row["samples"] == 240 + 60
    assert 0.0 <= row["corrected"] <= 1.0 and row["eval_runs"] == 1
    assert (tmp_path / "dagger" / "policy.pt").exists()
    corr = read_recordings(tmp_path / "dagger" / "round1" / "corrections.mcap")
    assert "executed_steer" in corr["truth"].keys()
    _, art = load_network(res["artifact"], head="policy")
    assert art["metrics"]["initialised_from_policy"]
    # dagger.lapses reaches the corrections session: P's driving lapses, the file says so.
    cfg.lapses, cfg.eval_runs = 0.3, 0
    dagger(cfg, recordings["demos"], first["artifact"], tmp_path / "lapses", progress=False)
    meta = summarize(tmp_path / "lapses" / "round1" / "corrections.mcap")["metadata"]
    assert (
        float(meta["lapses"]) == 0.3
        and "lapses"
        not in summarize(tmp_path / "dagger" / "round1" / "corrections.mcap")["metadata"]
    )
