"""Pass one over a recording: everything but the pixels, checked, in a RecordingTable."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from . import mcap_format as fmt
from .mcap_format import RecordingError
from .scan import McapScan

PathLike = str | Path


@dataclass
class RecordingTable:
    """Everything in one recording but the pixels (small: a few numbers per sample)."""

    path: Path
    meta: dict[str, str]
    height: int
    width: int
    n: int
    truncated: bool
    steer: list[int]
    pedal: list[int]
    labels: dict[int, int]  # sample -> +1 / -1, only labelled samples
    episodes: dict[int, dict]  # first sample -> episode event
    truth: dict[str, list]  # key -> value per sample, None where a sample lacks the key
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    counts: dict[str, int] = field(default_factory=dict)  # topic -> messages


def _check_channels(scan: McapScan, n: int) -> None:
    ours = [t for t in fmt.TOPICS if t in scan.channels]
    if n == 0 and scan.truncated:
        raise RecordingError(
            scan.path,
            "truncated before its first complete chunk, so it holds no sample",
            "its recorder was killed within its first second: record again",
        )
    if not ours and fmt.RECORDING_METADATA not in scan.metadata:
        found = ", ".join(sorted(scan.channels)) or "none"
        raise RecordingError(
            scan.path,
            f"an MCAP file without steer-torchrl channels (its topics: {found})",
            "read only recordings written by steer_torchrl.data.Recorder",
        )
    missing = [t for t in fmt.TOPICS if t not in scan.channels]
    if missing:
        raise RecordingError(
            scan.path,
            f"missing channel(s) {', '.join(missing)} (has {', '.join(sorted(scan.channels))})",
            "the file is incomplete or was edited by another tool: record it again",
        )
    for topic, schema in _SCHEMAS.items():
        if scan.channels[topic] != schema:
            raise RecordingError(
                scan.path, f"{topic} has schema {scan.channels[topic]!r}, not {schema}",
                "read only recordings written by steer_torchrl.data.Recorder",
            )  # fmt: skip


def _image_size(path: Path, payload: memoryview) -> tuple[int, int]:
    try:
        h, w, enc, step, data = fmt.decode_raw_image(payload)
    except ValueError as e:
        raise RecordingError(path, f"bad /screen message ({e})", "record it again") from None
    if enc != "rgb8" or step != 3 * w or len(data) != h * step:
        raise RecordingError(
            path, f"/screen frame is {enc} {h}x{w} step {step}, not rgb8", "record it again"
        )
    return h, w


_SCHEMAS = {  # topic -> the schema name Recorder gives it
    t: fmt.RAW_IMAGE if t == fmt.SCREEN else fmt.JSON_SCHEMAS[t]["title"] for t in fmt.TOPICS
}


def _key(v: object) -> int:
    if not isinstance(v, int) or v not in (0, 1, 2):
        raise ValueError(f"key {v!r} is not 0, 1 or 2")
    return v


def _truth_value(v: object) -> bool | int | float:
    if not isinstance(v, bool | int | float):
        raise ValueError(f"truth value {v!r} is not a number or bool")
    return v


def read_table(path: PathLike) -> RecordingTable:
    """Read everything but the pixels of one recording (decodes no frame).

    Raises:
        RecordingError: the file is foreign, corrupted, lacks a channel or holds no sample.
    """
    scan = McapScan(path)
    steer: list[int] = []
    pedal: list[int] = []
    labels: dict[int, int] = {}
    episodes: dict[int, dict] = {}
    truth: dict[str, list] = {}
    n_truth = n_screen = 0
    size: tuple[int, int] | None = None
    for topic, seq, _, payload in scan.messages():
        if topic not in _SCHEMAS:
            continue  # another tool's channel: not ours to read
        if scan.channels[topic] != _SCHEMAS[topic]:
            raise RecordingError(
                scan.path, f"{topic} has schema {scan.channels[topic]!r}, not {_SCHEMAS[topic]}",
                "read only recordings written by steer_torchrl.data.Recorder",
            )  # fmt: skip
        try:
            if topic == fmt.SCREEN:
                hw = _image_size(scan.path, payload)
                if size is not None and hw != size:
                    raise RecordingError(
                        scan.path, f"frame size changes at sample {seq}", "record again"
                    )
                size, expected, n_screen = hw, n_screen, n_screen + 1
            elif topic == fmt.KEYS:
                k = json.loads(bytes(payload))
                steer.append(_key(k["steer"]))
                pedal.append(_key(k["pedal"]))
                expected = len(steer) - 1
            elif topic == fmt.TRUTH:
                for key, v in json.loads(bytes(payload)).items():
                    truth.setdefault(key, [None] * n_truth).append(_truth_value(v))
                n_truth += 1
                for col in truth.values():
                    if len(col) < n_truth:
                        col.append(None)
                expected = n_truth - 1
            elif topic == fmt.LABEL:
                labels[seq] = int(json.loads(bytes(payload))["label"])
                if labels[seq] not in (-1, 1):
                    raise ValueError(f"label {labels[seq]}")
                continue
            else:
                episodes[seq] = dict(json.loads(bytes(payload)))
                continue
        except RecordingError:
            raise
        except (ValueError, KeyError, TypeError, AttributeError) as e:
            raise RecordingError(
                scan.path, f"bad {topic} message at sample {seq} ({e!r})", "record it again"
            ) from None
        if seq != expected:  # Recorder writes samples 0, 1, 2, ... on each channel
            raise RecordingError(
                scan.path, f"{topic} has sample {seq} where {expected} was due", "record it again"
            )
    n = min(n_screen, len(steer), n_truth)
    _check_channels(scan, n)
    if not scan.truncated and not n_screen == len(steer) == n_truth:
        raise RecordingError(
            scan.path, "samples lack a /screen, /keys or /truth message", "record again"
        )
    if n == 0 or size is None:
        raise RecordingError(
            scan.path, "the recording holds no sample", "delete it or record again"
        )
    meta = scan.metadata.get(fmt.RECORDING_METADATA, {})
    return RecordingTable(
        path=scan.path, meta=meta, height=size[0], width=size[1], n=n, truncated=scan.truncated,
        steer=steer[:n], pedal=pedal[:n], labels={i: v for i, v in labels.items() if i < n},
        episodes={i: e for i, e in episodes.items() if i < n},
        truth={k: col[:n] for k, col in truth.items()}, channels=dict(scan.channels),
        counts=dict(scan.counts),
    )  # fmt: skip
