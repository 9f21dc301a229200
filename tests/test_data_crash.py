"""A recorder killed with SIGKILL loses at most the last second (10 samples at 10 Hz)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from steer_torchrl.data import RecordingTruncatedWarning, read_recordings, summarize
from steer_torchrl.data.synthetic import noise_frame, synthetic_sample

# Writes samples as fast as it can, forever, printing how many add() calls have returned
# (first the writer process's pid, or 0).
CHILD = r"""
import sys
from steer_torchrl.data.recording.recorder import Recorder
from steer_torchrl.data.synthetic import noise_frame, synthetic_sample

background = {"1": True, "0": False}.get(sys.argv[2], sys.argv[2])
rec = Recorder(sys.argv[1], kind="reward-labels", background=background)
print(rec._process.pid if rec._process is not None else 0, flush=True)
i = 0
while True:
    if i % 20 == 0:
        rec.begin_episode()
    rec.add(noise_frame(i, 96, 128), **synthetic_sample(i))
    i += 1
    print(i, flush=True)
"""


def _gone(pid: int) -> bool:
    """Whether process ``pid`` (not ours to wait for) has exited."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rpartition(")")[2].split()[0] in ("Z", "X")
    except FileNotFoundError:
        return True


def _wait_gone(pid: int, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while not _gone(pid):
        assert time.monotonic() < deadline, f"the writer process {pid} did not exit"
        time.sleep(0.02)


@pytest.mark.parametrize(
    "background, kill_writer",
    [("0", False), ("process", False), ("process", True)],
    ids=["inline", "process", "process-and-writer"],
)
def test_sigkill_loses_at_most_one_second(tmp_path, background, kill_writer):
    """SIGKILL of the recording process; with a writer process, of it too (first: the worst)."""
    if background == "process" and not os.path.isdir("/proc"):
        pytest.skip("needs /proc to see the writer process exit")
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path), background], stdout=subprocess.PIPE, text=True
    )
    try:
        writer = int(proc.stdout.readline())
        written = 0
        for line in proc.stdout:
            written = int(line)
            if written >= 87:
                break
        if kill_writer:
            os.kill(writer, signal.SIGKILL)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait(timeout=30)
        proc.stdout.close()
    assert written >= 87, "the child stopped early"
    if writer:  # Linux kills it with its parent; elsewhere it writes what it has and exits
        _wait_gone(writer)
    with pytest.warns(RecordingTruncatedWarning):
        td = read_recordings(path)
    n = td.batch_size[0]
    assert n >= written - 10
    for i in range(n):
        s = synthetic_sample(i)
        assert td["pixels"][i].numpy().tobytes() == noise_frame(i, 96, 128).tobytes()
        assert td["action"][i].long().argmax().item() == s["steer"]
        assert td["label"][i].item() == (s["label"] or 0)
    assert td["is_init"].nonzero().flatten().tolist() == list(range(0, n, 20))
    info = summarize(path)
    assert info["truncated"] and info["samples"] == n


@pytest.mark.parametrize("background", ["inline", "process"])
def test_forgotten_close_still_completes_the_file(tmp_path, background):
    path = tmp_path / "forgotten.mcap"
    script = (
        "import sys\n"
        "from steer_torchrl.data.recording.recorder import Recorder\n"
        "from steer_torchrl.data.synthetic import noise_frame\n"
        "rec = Recorder(sys.argv[1], background=sys.argv[2])\n"
        "for i in range(12):\n"
        "    rec.add(noise_frame(i), steer=1)\n"
    )
    subprocess.run([sys.executable, "-c", script, str(path), background], check=True, timeout=60)
    info = summarize(path)
    assert not info["truncated"] and info["samples"] == 12


def test_an_inline_write_failure_is_reported_and_refuses_more(tmp_path):
    from steer_torchrl.data import Recorder

    rec = Recorder(tmp_path / "fail.mcap", background=False)
    rec.add(noise_frame(0), steer=0)

    def fail(*args, **kwargs):
        raise OSError("disk full")

    rec._writer.add_message = fail  # what a full disk would do
    with pytest.raises(RuntimeError, match="disk full"):
        rec.add(noise_frame(1), steer=0)
    with pytest.raises(RuntimeError, match="disk full"):  # a half-written sample: no more
        rec.add(noise_frame(2), steer=0)
    with pytest.raises(RuntimeError, match="disk full"):
        rec.close()
