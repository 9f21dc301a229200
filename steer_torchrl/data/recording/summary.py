"""summarize: what a recording holds, for the ``inspect`` command, without decoding frames."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mcap.reader import make_reader

from . import mcap_format as fmt
from .scan import McapScan
from .table import read_table


def _from_footer(path: Path) -> dict[str, Any] | None:
    """Read a closed recording's summary section only: no chunk is touched."""
    try:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            meta = {m.name: m.metadata for m in reader.iter_metadata()}
    except Exception:  # anything odd: let the full scan name the problem
        return None
    if summary is None or summary.statistics is None or fmt.SUMMARY_METADATA not in meta:
        return None
    counts = summary.statistics.channel_message_counts
    channels = {
        c.topic: (summary.schemas[c.schema_id].name if c.schema_id in summary.schemas else "",
                  counts.get(cid, 0))
        for cid, c in summary.channels.items()
    }  # fmt: skip
    s = meta[fmt.SUMMARY_METADATA]
    rec = meta.get(fmt.RECORDING_METADATA, {})
    return _report(path, rec, int(s["samples"]), int(s["episodes"]), int(s["label_pos"]),
                   int(s["label_neg"]), json.loads(s["tracks"]), channels, False)  # fmt: skip


def _report(
    path: Path,
    rec: dict[str, str],
    samples: int,
    episodes: int,
    pos: int,
    neg: int,
    tracks: list[str],
    channels: dict[str, tuple[str, int]],
    truncated: bool,
) -> dict[str, Any]:
    rate = float(rec.get("sample_rate_hz", 10.0))
    labelled = pos + neg
    return {
        "path": str(path),
        "samples": samples,
        "duration_s": samples / rate,
        "sample_rate_hz": rate,
        "kind": rec.get("kind", ""),
        "tracks": tracks,
        "instructor": rec.get("instructor", ""),
        "frame_size": (int(rec.get("frame_height", 0)), int(rec.get("frame_width", 0))),
        "episodes": episodes,
        "labels": {
            "pos": pos,
            "neg": neg,
            "fraction_pos": pos / labelled if labelled else None,
            "fraction_labelled": labelled / samples if samples else 0.0,
        },
        "channels": [
            {"topic": t, "schema": schema, "messages": n}
            for t, (schema, n) in sorted(channels.items())
        ],
        "truncated": truncated,
        "start_time_ns": int(rec.get("start_time_ns", 0)),
        "metadata": json.loads(rec.get("extra", "{}")),
    }


def summarize(path: str | Path) -> dict[str, Any]:
    """Describe a recording: samples, duration, channels, labels, tracks, kind, frame size.

    A closed recording is described from its MCAP summary section alone (instant); a
    truncated one is scanned (chunks decompressed, frames not decoded) and flagged
    ``truncated``.

    Returns:
        A dict with ``samples``, ``duration_s``, ``sample_rate_hz``, ``kind``, ``tracks``,
        ``instructor``, ``frame_size`` (H, W), ``episodes``, ``labels`` (``pos``, ``neg``,
        ``fraction_pos``, ``fraction_labelled``), ``channels`` (``topic``, ``schema``,
        ``messages``), ``truncated``, ``start_time_ns``, ``metadata``.

    Raises:
        RecordingError: the file is not a readable recording.

    Examples:
        >>> info = summarize("run.mcap")  # doctest: +SKIP
        >>> info["samples"], info["labels"]["fraction_pos"]  # doctest: +SKIP
        (1200, 0.61)
    """
    path = Path(path)
    if McapScan(path).complete:  # checks the magic bytes too
        report = _from_footer(path)
        if report is not None:
            return report
    t = read_table(path)
    channels = {topic: (schema, t.counts.get(topic, 0)) for topic, schema in t.channels.items()}
    for topic in fmt.PER_SAMPLE_TOPICS:  # a truncated tail's partial sample is not counted
        channels[topic] = (channels[topic][0], t.n)
    channels[fmt.LABEL] = (channels[fmt.LABEL][0], len(t.labels))
    channels[fmt.EPISODE] = (channels[fmt.EPISODE][0], len(t.episodes))
    pos = sum(1 for v in t.labels.values() if v > 0)
    tracks = sorted({e.get("track", t.meta.get("track", "")) for e in t.episodes.values()})
    return _report(path, t.meta, t.n, max(1, len(t.episodes)), pos, len(t.labels) - pos,
                   tracks, channels, t.truncated)  # fmt: skip
