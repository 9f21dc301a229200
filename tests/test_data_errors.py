"""Bad files: truncated, corrupted, foreign, missing a channel. One error type, one line."""

from __future__ import annotations

import io
import json
import warnings

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from steer_torchrl.data import (
    RecordingError,
    RecordingTruncatedWarning,
    read_recordings,
    summarize,
)
from steer_torchrl.data.recording import mcap_format as fmt
from steer_torchrl.data.synthetic import noise_frame, write_synthetic


def _raises_one_line(path, match: str) -> RecordingError:
    for fn in (read_recordings, summarize):
        with pytest.raises(RecordingError, match=match) as info:
            fn(path)
        msg = str(info.value)
        assert "\n" not in msg and str(path) in msg and "; " in msg  # file; problem; what to do
    return info.value


@pytest.fixture(scope="module")
def good(tmp_path_factory):
    path = tmp_path_factory.mktemp("good") / "good.mcap"
    return write_synthetic(path, 40, episode_len=15), path.read_bytes()


def _chunk_spans(data: bytes) -> list[tuple[int, int]]:
    summary = make_reader(io.BytesIO(data)).get_summary()
    return [(c.chunk_start_offset, c.chunk_length) for c in summary.chunk_indexes]


def test_truncated_file_reads_up_to_last_complete_chunk(good, tmp_path):
    _, data = good
    start, length = _chunk_spans(data)[4]  # cut inside the 5th chunk: chunks 0-3 survive
    path = tmp_path / "cut.mcap"
    path.write_bytes(data[: start + length // 2])
    with pytest.warns(RecordingTruncatedWarning, match="cut.mcap"):
        td = read_recordings(path)
    assert td.batch_size[0] == 20  # 4 chunks of 5 samples
    assert all(td["pixels"][i].numpy().tobytes() == noise_frame(i).tobytes() for i in range(20))
    info = summarize(path)
    assert info["truncated"] and info["samples"] == 20 and info["episodes"] == 2


def test_every_truncation_point_reads_a_correct_prefix_or_says_why(good, tmp_path):
    _, data = good
    full = read_recordings(good[0])
    path = tmp_path / "cut.mcap"
    for cut in np.linspace(0, len(data) - 1, 41).astype(int):
        path.write_bytes(data[:cut])
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", RecordingTruncatedWarning)
                td = read_recordings(path)
        except RecordingError as e:
            assert "\n" not in str(e)
            assert "not an MCAP" in str(e) or "truncated" in str(e)
            continue
        n = td.batch_size[0]
        assert n >= 5 and (td == full[:n]).all()


def test_truncated_before_first_chunk(good, tmp_path):
    _, data = good
    path = tmp_path / "early.mcap"
    path.write_bytes(data[: _chunk_spans(data)[0][0] + 10])
    _raises_one_line(path, "truncated before its first complete chunk")


def test_corrupted_chunk(good, tmp_path):
    _, data = good
    start, length = _chunk_spans(data)[len(_chunk_spans(data)) // 2]
    bad = bytearray(data)
    middle = start + length // 2
    bad[middle : middle + 64] = np.random.default_rng(0).integers(0, 256, 64, np.uint8).tobytes()
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(bad))
    with pytest.raises(RecordingError, match="corrupted at byte") as e:
        read_recordings(path)
    assert "\n" not in str(e.value) and "corrupt.mcap" in str(e.value)


def test_random_damage_never_returns_wrong_data(good, tmp_path):
    src, data = good
    full = read_recordings(src)
    rng = np.random.default_rng(1)
    path = tmp_path / "damaged.mcap"
    for pos in rng.integers(8, len(data) - 64, 30):
        bad = bytearray(data)
        bad[pos : pos + 16] = rng.integers(0, 256, 16, np.uint8).tobytes()
        path.write_bytes(bytes(bad))
        try:
            td = read_recordings(path)
        except RecordingError as e:
            assert "\n" not in str(e)
            continue
        assert (td == full).all()  # the damage hit an index the reader does not need


@pytest.mark.parametrize(
    "content", [b"", b"hello, not a recording\n", b"\x89PNG\r\n\x1a\n" + bytes(100)]
)
def test_not_an_mcap_file(tmp_path, content):
    path = tmp_path / "foreign.mcap"
    path.write_bytes(content)
    _raises_one_line(path, "not an MCAP file")


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="cannot open"):
        read_recordings(tmp_path / "nope.mcap")


def test_foreign_mcap(tmp_path):
    path = tmp_path / "other.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        sid = w.register_schema("Pose", "jsonschema", b"{}")
        cid = w.register_channel("/pose", "json", sid)
        for i in range(5):
            w.add_message(cid, log_time=i, data=json.dumps({"x": i}).encode(), publish_time=i)
        w.finish()
    _raises_one_line(path, "without steer-torchrl channels")


def test_missing_channel(tmp_path):
    path = tmp_path / "partial.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(fmt.RECORDING_METADATA, {"kind": "demos"})
        ids = fmt.register_channels(w, topics=(fmt.SCREEN, fmt.KEYS, fmt.LABEL, fmt.EPISODE))
        prefix = fmt.raw_image_prefix(48, 64)
        for i in range(5):
            w.add_message(ids[fmt.SCREEN], i, fmt.encode_raw_image(noise_frame(i), i, prefix), i, i)
            w.add_message(ids[fmt.KEYS], i, b'{"steer":0,"pedal":0}', i, i)
        w.finish()
    _raises_one_line(path, "missing channel.*/truth")


def test_frame_sizes_must_match_across_files(tmp_path):
    a = write_synthetic(tmp_path / "a.mcap", 3)
    b = write_synthetic(tmp_path / "b.mcap", 3, frame=lambda i: noise_frame(i, 10, 10))
    with pytest.raises(RecordingError, match="frame size|10x10"):
        read_recordings([a, b])


def test_our_topic_names_with_other_schemas(tmp_path):
    path = tmp_path / "lookalike.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        ids = {}
        for topic in fmt.TOPICS:
            sid = w.register_schema(f"other{topic.replace('/', '.')}", "jsonschema", b"{}")
            ids[topic] = w.register_channel(topic, "json", sid)
        for i in range(3):
            w.add_message(ids[fmt.KEYS], i, b'{"left": true}', i, i)
        w.finish()
    _raises_one_line(path, "has schema")


def test_bad_message_content(tmp_path):
    path = tmp_path / "badkeys.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start()
        w.add_metadata(fmt.RECORDING_METADATA, {"kind": "demos"})
        ids = fmt.register_channels(w)
        w.add_message(ids[fmt.KEYS], 0, b'{"steer": 7, "pedal": 0}', 0, 0)
        w.finish()
    _raises_one_line(path, r"bad /keys message at sample 0")
