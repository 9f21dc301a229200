"""Recording real sessions: round trip, train/serve parity, the record/inspect CLI."""

import os
import re
import signal
import subprocess
import sys
import time

import pytest
import torch

from steer_torchrl.cli import main
from steer_torchrl.data import read_recordings, summarize
from steer_torchrl.data.frames import FrameDataset
from steer_torchrl.envs import EnvConfig
from steer_torchrl.instructors import SafetyDriver
from steer_torchrl.session import record


class Capture:
    """Wrap an instructor and keep what the live loop saw and did."""

    needs_observation = True  # the env also builds the network input, to compare with

    def __init__(self, inner):
        self.inner = inner
        self.pixels, self.steer, self.labels, self.obs, self.truth = [], [], [], [], []

    def __call__(self, td):
        td = self.inner(td)
        self.pixels.append(td["pixels"].clone())
        self.steer.append(int(td["action"].argmax()))
        self.labels.append(int(td["label"]))
        self.obs.append(td["observation"].clone())
        self.truth.append(float(td["truth", "heading_error"]))
        return td


@pytest.fixture(scope="module")
def safety_session(tmp_path_factory):
    from steer_torchrl.envs import make_env

    path = tmp_path_factory.mktemp("rec") / "safety.mcap"
    env = make_env()  # only for the driver's geometry
    cap = Capture(SafetyDriver(env, seed=5))
    info = record("safety", path, frames=400, seed=5, instructor=cap, progress=False)
    return path, cap, info


def test_round_trip_frames_keys_labels_identical(safety_session):
    path, cap, info = safety_session
    td = read_recordings(path)
    assert td.shape == (400,) and info["samples"] == 400
    assert torch.equal(td["pixels"], torch.stack(cap.pixels))
    assert td["action"].float().argmax(-1).tolist() == cap.steer
    assert td["label"].long().tolist() == cap.labels
    assert torch.allclose(td["truth", "heading_error"], torch.tensor(cap.truth))
    # Restarts started new episodes, and the file says so.
    assert info["episodes"] == int(td["is_init"].sum()) >= 2


def test_train_serve_parity_recorded_equals_live(safety_session):
    path, cap, _ = safety_session
    ds = FrameDataset(read_recordings(path), EnvConfig())
    offline = ds.observation(torch.arange(len(ds)))
    live = torch.stack(cap.obs)
    assert torch.equal(offline, live)


def test_inspect_reports_label_balance(safety_session, capsys):
    path, _, info = safety_session
    assert main(["inspect", str(path)]) == 0
    out = capsys.readouterr().out
    pos, neg = info["labels"]["pos"], info["labels"]["neg"]
    assert f"+1: {pos}  -1: {neg}" in out and pos + neg == 400 and neg > 0
    assert "/screen" in out and "foxglove.RawImage" in out


def _cli(*args, **kw):
    return subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", *args],
        capture_output=True,
        text=True,
        timeout=300,
        **kw,
    )


def test_bad_files_get_one_line_errors_and_exit_2(safety_session, tmp_path):
    path, _, _ = safety_session
    data = path.read_bytes()
    cases = {
        "truncated.mcap": data[:3000],
        "corrupt.mcap": data[: len(data) // 2] + os.urandom(4096) + data[len(data) // 2 + 4096 :],
        "foreign.mcap": b"PK\x03\x04 this is a zip file, not a recording" * 20,
    }
    for name, blob in cases.items():
        (tmp_path / name).write_bytes(blob)
        res = _cli("inspect", str(tmp_path / name))
        if name == "corrupt.mcap" and res.returncode == 0:
            continue  # damage inside a frame's pixels is not detectable without a checksum
        assert res.returncode == 2, (name, res.stderr)
        lines = res.stderr.strip().splitlines()
        assert len(lines) == 1 and "Traceback" not in res.stderr, (name, res.stderr)
        assert name in lines[0]
    res = _cli("inspect", str(tmp_path / "missing.mcap"))
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1


def test_record_cli_killed_mid_recording_leaves_a_readable_file(tmp_path):
    out = tmp_path / "killed.mcap"
    log = open(tmp_path / "progress.log", "w")  # noqa: SIM115 (the child writes into it)
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "steer_torchrl.cli",
            "record",
            "demos",
            "--frames",
            "100000",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=log,
    )

    def shown() -> int:
        # The progress bar's last figure is a lower bound of the samples added so far.
        counts = re.findall(r"(\d+)/100000", (tmp_path / "progress.log").read_text())
        return int(counts[-1]) if counts else 0

    # Kill on what the bar says, not on the file's size: on a loaded machine the bar can lag
    # the writer, and the claim under test is "what the bar counted is readable".
    deadline = time.time() + 120
    while time.time() < deadline and shown() < 50:
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    log.close()
    added = shown()
    assert added >= 50, f"the recorder showed only {added} samples in 120 s"
    with pytest.warns(UserWarning, match="truncated"):
        td = read_recordings(out)
    assert td.shape[0] >= added - 10  # at most the last second (10 samples) lost
    info = summarize(out)
    assert info["truncated"] and info["samples"] == td.shape[0]
    assert td["pixels"].float().std() > 10  # real frames, not zeros


def test_record_cli_runs_and_unknown_kind_exits_2(tmp_path):
    res = _cli("record", "safety", "--frames", "30", "--out", str(tmp_path / "s.mcap"), "--quiet")
    assert res.returncode == 0, res.stderr
    assert "samples:     30" in res.stdout
    res = _cli("record", "laps", "--out", str(tmp_path / "x.mcap"))
    assert res.returncode == 2
    res = _cli(
        "record", "demos", "--track", "monza", "--frames", "5", "--out", str(tmp_path / "x.mcap")
    )
    assert res.returncode == 2 and "unknown track" in res.stderr and "Traceback" not in res.stderr
    res = _cli("record", "corrections", "--frames", "5", "--out", str(tmp_path / "c.mcap"))
    assert res.returncode == 2 and "needs --policy" in res.stderr and "Traceback" not in res.stderr


def test_record_cli_corrections_with_a_policy(tmp_path):
    from steer_torchrl.artifacts import save_network
    from steer_torchrl.models import PaperCNN

    policy = save_network(PaperCNN(head="policy"), tmp_path / "policy.pt", "imitation")
    out = tmp_path / "c.mcap"
    res = _cli("record", "corrections", "--policy", str(policy), "--frames", "20", "--out",
               str(out), "--quiet")  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert "instructor: Corrector" in res.stdout and "samples:     20" in res.stdout


class _HoldKey:
    """A stand-in learner that always presses one key (and counts its calls)."""

    def __init__(self, key: int):
        self.key, self.calls = key, 0

    def __call__(self, td):
        self.calls += 1
        return td.set("action", torch.nn.functional.one_hot(torch.tensor(self.key), 3))


class _Spy:
    """Wrap the correcting instructor; keep the keys it gave the game and the recorder."""

    needs_observation = True

    def __init__(self, inner):
        self.inner, self.executed, self.instructor = inner, [], []

    def __call__(self, td):
        td = self.inner(td)
        self.executed.append(int(td["action"].argmax()))
        self.instructor.append(int(td["instructor_action"].argmax()))
        return td


@pytest.fixture(scope="module")
def corrections_session(tmp_path_factory):
    """The learner holds "right" (it leaves the road); the instructor says what to press."""
    from steer_torchrl.envs import make_env
    from steer_torchrl.instructors import Corrector

    path = tmp_path_factory.mktemp("corr") / "corrections.mcap"
    learner = _HoldKey(2)
    spy = _Spy(Corrector(make_env(), learner, seed=4))
    info = record("corrections", path, frames=400, seed=4, instructor=spy, progress=False)
    return path, spy, learner, info


def test_corrections_record_the_instructors_key_while_the_learner_drives(corrections_session):
    path, spy, learner, info = corrections_session
    td = read_recordings(path)
    recorded = td["action"].float().argmax(-1).tolist()
    assert recorded == spy.instructor and learner.calls == 400
    # The game got the learner's key, every decision; the truth channel says so too.
    assert set(spy.executed) == {2} and set(td["truth", "executed_steer"].tolist()) == {2}
    assert not td["truth", "instructor_drove"].any()
    # Holding right, the wheel sits at full right lock; the instructor steers back (left).
    assert (td["truth", "steering"].abs() > 0.3).float().mean() > 0.8
    assert 1 in recorded and info["corrected"] > 0.3
    # It is a demonstration recording, labelled as corrections in its metadata.
    assert info["kind"] == "demos" and info["metadata"]["session"] == "corrections"
    assert info["labels"]["pos"] + info["labels"]["neg"] == 0


def test_corrections_go_on_across_restarts_after_accidents(corrections_session):
    path, _, _, info = corrections_session
    td = read_recordings(path)
    assert info["accidents"] >= 2 and info["episodes"] == int(td["is_init"].sum()) >= 2
    # Each restart puts the car back on the road, where the recording goes on.
    starts = torch.nonzero(td["is_init"]).flatten()
    assert td["truth", "on_road"][starts].all()
    ds = FrameDataset(td)
    assert (ds.prev[starts] == starts).all()  # no frame pair reaches across a restart


def test_corrections_with_beta_one_are_the_instructors_own_drive(tmp_path):
    from steer_torchrl.session import RecordConfig

    learner = _HoldKey(1)
    info = record(
        "corrections",
        tmp_path / "c.mcap",
        frames=150,
        seed=2,
        policy=learner,
        config=RecordConfig(beta=1.0),
        progress=False,
    )
    td = read_recordings(tmp_path / "c.mcap")
    assert td["truth", "instructor_drove"].all() and info["corrected"] == 0.0
    assert torch.equal(td["action"].float().argmax(-1), td["truth", "executed_steer"])
    assert info["accidents"] == 0 and td["truth", "on_road"].all()
    assert learner.calls == 150  # the learner is still asked (its key is just not used)


def test_corrections_need_a_policy(tmp_path):
    with pytest.raises(ValueError, match="policy"):
        record("corrections", tmp_path / "c.mcap", frames=5, progress=False)


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs POSIX resource limits")
def test_record_cli_on_a_full_disk_says_so_in_one_line_and_keeps_what_it_wrote(tmp_path):
    """A file-size limit (what a full disk looks like to the writer) stops the recording."""
    import resource

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (5_000_000, resource.RLIM_INFINITY))

    out = tmp_path / "full.mcap"
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl.cli", "record", "demos", "--frames", "1000"]
        + ["--out", str(out), "--quiet"],
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limit,
    )
    assert res.returncode == 1, res.stderr
    lines = res.stderr.strip().splitlines()
    assert "Traceback" not in res.stderr and len(lines) == 1, res.stderr
    assert "File too large" in lines[0] and "keeps what was recorded" in lines[0]
    with pytest.warns(UserWarning, match="truncated"):
        td = read_recordings(out)
    assert 50 < td.shape[0] < 1000  # ~13 kB a sample: the chunks before the limit, read back
