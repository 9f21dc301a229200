"""Recorder(background="process"): the writer process, its errors and its end."""

from __future__ import annotations

import os
import resource
import signal

import pytest

from steer_torchrl.data import Recorder, read_recordings, summarize
from steer_torchrl.data.recording import mcap_format as fmt
from steer_torchrl.data.recording.mcap_writer import raw_image_head
from steer_torchrl.data.recording.recorder import default_background
from steer_torchrl.data.synthetic import noise_frame, synthetic_sample, write_synthetic


def test_raw_image_head_and_pixels_parse_as_foxglove_raw_image():
    """What the writer process sends is a real RawImage (protobuf's own parser reads it)."""
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    prefix = fmt.raw_image_prefix(288, 384)
    frame = noise_frame(3, 288, 384)
    for t in (0, 1, 10**9 + 7, 1_765_000_000_123_456_789):
        img = RawImage.FromString(raw_image_head(t, frame.nbytes, prefix) + frame.tobytes())
        assert (img.timestamp.seconds, img.timestamp.nanos) == divmod(t, 10**9)
        assert (img.height, img.width, img.step, img.encoding) == (288, 384, 384 * 3, "rgb8")
        assert img.frame_id == "screen" and img.data == frame.tobytes()


def test_background_values(tmp_path):
    assert default_background() in ("process", "inline")
    for value, mode in [(True, "process"), (False, "inline"), ("process", "process")]:
        with Recorder(tmp_path / f"{mode}-{value}.mcap", background=value) as rec:
            assert rec.background == mode
    for gone in ("fork", "thread"):  # the writer thread was dropped: slower than inline
        with pytest.raises(ValueError, match="background"):
            Recorder(tmp_path / "x.mcap", background=gone)


def test_round_trip_and_the_child_is_reaped(tmp_path):
    path = tmp_path / "p.mcap"
    with Recorder(path, kind="safety", background="process", chunk_samples=3) as rec:
        proc = rec._process._proc
        for i in range(31):
            if i % 10 == 0:
                rec.begin_episode(note="x" * 100_000)  # a message larger than a pipe holds
            rec.add(noise_frame(i), **synthetic_sample(i))
    assert proc.returncode == 0  # reaped: no zombie
    td = read_recordings(path)
    assert td.batch_size[0] == 31
    assert all(td["pixels"][i].numpy().tobytes() == noise_frame(i).tobytes() for i in range(31))
    assert td["is_init"].nonzero().flatten().tolist() == [0, 10, 20, 30]
    info = summarize(path)
    assert not info["truncated"] and info["samples"] == 31 and info["episodes"] == 4


def test_empty_recording(tmp_path):
    path = tmp_path / "empty.mcap"
    Recorder(path, background="process").close()
    info = summarize(path)
    assert info["samples"] == 0 and not info["truncated"]


def test_torch_frames(tmp_path):
    torch = pytest.importorskip("torch")
    path = write_synthetic(
        tmp_path / "t.mcap", 12, frame=lambda i: torch.from_numpy(noise_frame(i)),
        background="process",
    )  # fmt: skip
    td = read_recordings(path)
    assert all(td["pixels"][i].numpy().tobytes() == noise_frame(i).tobytes() for i in range(12))


def test_error_in_the_writer_process_is_raised(tmp_path):
    """A full disk (here: a file size limit the child inherits) stops the recording."""
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (200_000, hard))
    try:
        rec = Recorder(tmp_path / "full.mcap", background="process", compression="none")
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
    proc = rec._process._proc
    with pytest.raises(RuntimeError, match="File too large") as info:
        for i in range(200):  # ~9 kB a sample
            rec.add(noise_frame(i), steer=0)
    assert "writer process" in str(info.value)
    assert "Traceback" in "".join(getattr(info.value.__cause__, "__notes__", []))
    with pytest.raises(RuntimeError, match="writing failed"):
        rec.add(noise_frame(0), steer=0)
    with pytest.raises(RuntimeError, match="File too large"):
        rec.close()
    assert proc.returncode == 1
    rec.close()  # idempotent


def test_killed_writer_process_is_reported(tmp_path):
    rec = Recorder(tmp_path / "k.mcap", background="process")
    rec.add(noise_frame(0), steer=0)
    os.kill(rec._process.pid, signal.SIGKILL)
    with pytest.raises(RuntimeError, match="killed by signal 9"):
        for i in range(1, 50):
            rec.add(noise_frame(i), steer=0)
    with pytest.raises(RuntimeError, match="killed by signal 9"):
        rec.close()
    assert rec._process._proc.returncode == -signal.SIGKILL


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_a_forks_copy_does_not_close_the_recording(tmp_path):
    path = tmp_path / "fork.mcap"
    rec = Recorder(path, background="process")
    rec.add(noise_frame(0), steer=0)
    pid = os.fork()
    if pid == 0:  # what a forked worker's atexit would do
        rec.close()
        os._exit(0)
    os.waitpid(pid, 0)
    for i in range(1, 12):
        rec.add(noise_frame(i), steer=0)
    rec.close()
    info = summarize(path)
    assert info["samples"] == 12 and not info["truncated"]


def test_a_writer_that_cannot_start_fails_the_constructor(tmp_path, monkeypatch):
    from steer_torchrl.data.recording import writer_process

    monkeypatch.setattr(writer_process, "_RECORDING_DIR", tmp_path / "a" / "b" / "nowhere")
    with pytest.raises(RuntimeError, match="cannot record.*ModuleNotFoundError.*while starting"):
        Recorder(tmp_path / "x.mcap", background="process")


def test_without_eventfd_the_bell_is_a_pipe(tmp_path, monkeypatch):
    from steer_torchrl.data.recording import writer_process

    monkeypatch.setattr(writer_process, "_EVENTFD", False)
    path = write_synthetic(tmp_path / "pipe.mcap", 23, background="process")
    td = read_recordings(path)
    assert all(td["pixels"][i].numpy().tobytes() == noise_frame(i).tobytes() for i in range(23))
    assert summarize(path)["samples"] == 23


def test_a_recorder_opened_in_a_thread_outlives_it(tmp_path):
    """The writer dies with its parent *thread* (PR_SET_PDEATHSIG): not with a worker thread."""
    import threading

    path = tmp_path / "thread.mcap"
    recs = []
    t = threading.Thread(target=lambda: recs.append(Recorder(path, background="process")))
    t.start()
    t.join()
    rec = recs[0]
    for i in range(23):
        rec.add(noise_frame(i), steer=0)
    rec.close()
    assert summarize(path)["samples"] == 23
