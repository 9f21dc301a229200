"""Round trips through the MCAP recording format: every frame, key, label, truth, episode."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from mcap.reader import make_reader

from steer_torchrl.data import Recorder, read_recordings, summarize
from steer_torchrl.data.recording import mcap_format as fmt
from steer_torchrl.data.synthetic import noise_frame, synthetic_sample, write_synthetic


def _check_sample(td, j: int, i: int, frame) -> None:
    """Sample ``j`` of ``td`` holds synthetic sample ``i``."""
    s = synthetic_sample(i)
    assert td["pixels"][j].numpy().tobytes() == frame(i).tobytes()
    assert td["action"][j].tolist() == [k == s["steer"] for k in range(3)]
    assert td["pedal"][j].item() == s["pedal"]
    assert td["has_label"][j].item() == (s["label"] is not None)
    assert td["label"][j].item() == (s["label"] or 0)
    for key, v in s["truth"].items():
        assert td["truth", key][j].item() == pytest.approx(v, abs=1e-6)


@pytest.mark.parametrize(
    "compression, background",
    [("zstd", True), ("lz4", False), ("none", True), ("zstd", "process"), ("none", "process")],
)
def test_round_trip(tmp_path, compression, background):
    n = 57  # not a multiple of the chunk: the last chunk is partial
    path = write_synthetic(
        tmp_path / "r.mcap", n, episode_len=20, compression=compression, background=background
    )
    td = read_recordings(path)
    assert td.batch_size == torch.Size([n])
    assert td["pixels"].dtype == torch.uint8 and td["pixels"].shape == (n, 48, 64, 3)
    assert td["action"].dtype == torch.bool and td["action"].shape == (n, 3)
    assert td["label"].dtype == torch.float32 and td["has_label"].dtype == torch.bool
    assert td["truth", "on_road"].dtype == torch.bool
    assert td["truth", "lane_index"].dtype == torch.int64
    assert td["truth", "speed"].dtype == torch.float32
    for i in range(n):
        _check_sample(td, i, i, noise_frame)
    assert td["is_init"].nonzero().flatten().tolist() == [0, 20, 40]
    assert td["episode"].tolist() == [i // 20 for i in range(n)]
    assert (td["recording"] == 0).all()


def test_default_frame_size_and_odd_sizes(tmp_path):
    for h, w in [(288, 384), (37, 53)]:
        frame = lambda i, h=h, w=w: noise_frame(i, h, w)  # noqa: E731
        path = write_synthetic(tmp_path / f"{h}x{w}.mcap", 7, frame=frame)
        td = read_recordings(path)
        assert td["pixels"].shape == (7, h, w, 3)
        assert all(td["pixels"][i].numpy().tobytes() == frame(i).tobytes() for i in range(7))
        assert summarize(path)["frame_size"] == (h, w)


def test_many_files_concatenate(tmp_path):
    a = write_synthetic(tmp_path / "a.mcap", 25, episode_len=10)
    b = write_synthetic(tmp_path / "b.mcap", 12, episode_len=100, kind="demos")
    td = read_recordings([a, b])
    assert td.batch_size == torch.Size([37])
    assert td["recording"].tolist() == [0] * 25 + [1] * 12
    assert td["is_init"].nonzero().flatten().tolist() == [0, 10, 20, 25]
    assert td["episode"].tolist() == [0] * 10 + [1] * 10 + [2] * 5 + [3] * 12  # unique ids
    assert not td["has_label"][25:].any() and td["has_label"][:25].any()
    for j in range(12):  # the demos file restarts at its own sample 0
        assert td["pixels"][25 + j].numpy().tobytes() == noise_frame(j).tobytes()
        assert td["action"][25 + j].long().argmax().item() == synthetic_sample(j)["steer"]


def test_generic_truth_keys(tmp_path):
    path = tmp_path / "t.mcap"
    with Recorder(path, kind="demos") as rec:
        rec.add(noise_frame(0), steer=0, truth={"a": 1, "flag": np.bool_(True)})
        rec.add(noise_frame(1), steer=2, truth={"a": 2.5, "extra": torch.tensor(7)})
        rec.add(noise_frame(2), steer=1)
    td = read_recordings(path)
    assert td["truth", "a"].dtype == torch.float32 and td["truth", "a"].tolist() == [1, 2.5, 0]
    assert td["truth", "flag"].tolist() == [True, False, False]
    assert td["truth", "extra"].dtype == torch.int64 and td["truth", "extra"].tolist() == [0, 7, 0]


def test_recorder_rejects_bad_samples(tmp_path):
    with Recorder(tmp_path / "bad.mcap", kind="demos") as rec:
        with pytest.raises(ValueError, match="uint8"):
            rec.add(np.zeros((4, 4, 3), np.float32), steer=0)
        rec.add(np.zeros((4, 4, 3), np.uint8), steer=0)
        with pytest.raises(ValueError, match="differs"):
            rec.add(np.zeros((5, 4, 3), np.uint8), steer=0)
        with pytest.raises(ValueError, match="steer"):
            rec.add(np.zeros((4, 4, 3), np.uint8), steer=3)
        with pytest.raises(ValueError, match="no labels"):
            rec.add(np.zeros((4, 4, 3), np.uint8), steer=0, label=1)
        with pytest.raises(ValueError, match="label"):
            rec.add(np.zeros((4, 4, 3), np.uint8), steer=0, label=2)
        rec.add(np.zeros((4, 4, 3), np.uint8), steer=0, label=0)  # 0: no label
        with pytest.raises(TypeError, match="scalar"):
            rec.add(np.zeros((4, 4, 3), np.uint8), steer=0, truth={"v": [1, 2]})
    with pytest.raises(ValueError, match="kind"):
        Recorder(tmp_path / "k.mcap", kind="labels")
    assert read_recordings(tmp_path / "bad.mcap").batch_size == torch.Size([2])


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_file_is_standard_mcap_foxglove_can_open(tmp_path, compression):
    """mcap's own reader reads it; the screen's schema is a real foxglove.RawImage descriptor."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    n = 12
    path = write_synthetic(tmp_path / "f.mcap", n, compression=compression)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == set(fmt.TOPICS)
        schema = summary.schemas[topics[fmt.SCREEN].schema_id]
        assert (schema.name, schema.encoding) == ("foxglove.RawImage", "protobuf")
        pool = descriptor_pool.DescriptorPool()  # as Foxglove does: from the file's schema only
        for fd in descriptor_pb2.FileDescriptorSet.FromString(schema.data).file:
            pool.Add(fd)
        RawImage = message_factory.GetMessageClass(pool.FindMessageTypeByName(schema.name))
        for topic in (fmt.KEYS, fmt.TRUTH, fmt.LABEL, fmt.EPISODE):
            s = summary.schemas[topics[topic].schema_id]
            assert s.encoding == "jsonschema" and topics[topic].message_encoding == "json"
            assert json.loads(s.data)["title"] == s.name
        period = 100_000_000
        times = []
        for _, channel, msg in reader.iter_messages(topics=[fmt.SCREEN, fmt.KEYS]):
            times.append((channel.topic, msg.sequence, msg.log_time))
            if channel.topic == fmt.SCREEN:
                img = RawImage.FromString(msg.data)
                assert (img.height, img.width, img.encoding, img.step) == (48, 64, "rgb8", 192)
                assert img.data == noise_frame(msg.sequence).tobytes()
                assert img.timestamp.ToNanoseconds() == msg.log_time
            else:
                assert json.loads(msg.data) == {
                    k: synthetic_sample(msg.sequence)[k] for k in ("steer", "pedal")
                }
        t0 = times[0][2]
        assert all(t == t0 + seq * period for _, seq, t in times)  # 10 Hz nominal clock
        assert summary.statistics.channel_message_counts[topics[fmt.SCREEN].id] == n
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert meta[fmt.RECORDING_METADATA]["kind"] == "reward-labels"
    assert meta[fmt.RECORDING_METADATA]["sample_rate_hz"] == "10.0"


def test_summarize(tmp_path):
    path = write_synthetic(tmp_path / "s.mcap", 45, episode_len=20, track="oval")
    info = summarize(path)
    labels = [synthetic_sample(i)["label"] for i in range(45)]
    pos, neg = labels.count(1), labels.count(-1)
    assert info["samples"] == 45 and info["duration_s"] == pytest.approx(4.5)
    assert info["episodes"] == 3 and info["tracks"] == ["track0", "track1"]
    assert info["kind"] == "reward-labels" and info["frame_size"] == (48, 64)
    assert info["labels"]["pos"] == pos and info["labels"]["neg"] == neg
    assert info["labels"]["fraction_pos"] == pytest.approx(pos / (pos + neg))
    counts = {c["topic"]: c["messages"] for c in info["channels"]}
    assert counts == {"/screen": 45, "/keys": 45, "/truth": 45, "/label": pos + neg, "/episode": 3}
    assert not info["truncated"]


def test_summarize_reads_no_chunk_of_a_closed_file(tmp_path, monkeypatch):
    from steer_torchrl.data.recording import scan

    path = write_synthetic(tmp_path / "s.mcap", 15)
    monkeypatch.setattr(scan.McapScan, "messages", lambda *a, **k: pytest.fail("scanned"))
    assert summarize(path)["samples"] == 15


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
@pytest.mark.parametrize("background", ["inline", "process"])
def test_caller_may_reuse_its_frame_buffer(tmp_path, compression, background):
    """Games render into one buffer; what is recorded is the frame at add() time."""
    buf = np.empty((48, 64, 3), np.uint8)
    path = tmp_path / "reuse.mcap"
    with Recorder(path, compression=compression, background=background) as rec:
        for i in range(13):
            buf[:] = noise_frame(i)
            rec.add(buf, steer=0)
    td = read_recordings(path)
    assert all(td["pixels"][i].numpy().tobytes() == noise_frame(i).tobytes() for i in range(13))
