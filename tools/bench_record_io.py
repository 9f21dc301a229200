"""Measure what recording a frame costs, for each candidate MCAP frame encoding.

The frames are synthetic top-down road renders (flat grass, grey road, dashed white lane lines,
a car, HUD digits; anti-aliased edges), drawn with cv2 and scrolled/curved from sample to sample
the way the game's screen moves. Every option writes a real MCAP file (10 samples per chunk,
flushed after each chunk, as the Recorder does) and reports the mean time per frame (encode +
chunk compression + write) and the file size per 1000 samples.

Examples:
    python tools/bench_record_io.py --samples 300
    python tools/bench_record_io.py --samples 300 --recorder   # also the Recorder vs a fake env
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import time
from collections.abc import Callable

import cv2
import numpy as np
from mcap.writer import CompressionType, Writer

from steer_torchrl.data.recording.mcap_format import (
    encode_raw_image,
    raw_image_descriptor_set,
    raw_image_prefix,
)
from steer_torchrl.data.recording.mcap_writer import ChunkWriter
from steer_torchrl.data.synthetic import road_frame


def _pb_raw() -> tuple[str, str, bytes, Callable[[np.ndarray, int], bytes]]:
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    def enc(f: np.ndarray, t: int) -> bytes:
        m = RawImage(width=f.shape[1], height=f.shape[0], encoding="rgb8", step=f.shape[1] * 3)
        m.timestamp.FromNanoseconds(t)
        m.data = f.tobytes()
        return m.SerializeToString()

    return "foxglove.RawImage", "protobuf", raw_image_descriptor_set(), enc


def _pb_png(level: int) -> tuple[str, str, bytes, Callable[[np.ndarray, int], bytes]]:
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    def enc(f: np.ndarray, t: int) -> bytes:
        ok, png = cv2.imencode(".png", f[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, level])
        m = CompressedImage(format="png", data=png.tobytes())
        m.timestamp.FromNanoseconds(t)
        return m.SerializeToString()

    fds = FileDescriptorSet()
    CompressedImage.DESCRIPTOR.file.dependencies[0].CopyToProto(fds.file.add())
    CompressedImage.DESCRIPTOR.file.CopyToProto(fds.file.add())
    return "foxglove.CompressedImage", "protobuf", fds.SerializeToString(), enc


def _json_raw() -> tuple[str, str, bytes, Callable[[np.ndarray, int], bytes]]:
    def enc(f: np.ndarray, t: int) -> bytes:
        msg = {"timestamp": {"sec": t // 10**9, "nsec": t % 10**9}, "frame_id": "screen",
               "width": f.shape[1], "height": f.shape[0], "encoding": "rgb8",
               "step": f.shape[1] * 3, "data": base64.b64encode(f.tobytes()).decode()}  # fmt: skip
        return json.dumps(msg).encode()

    return "foxglove.RawImage", "jsonschema", b"{}", enc


def _hand_raw() -> tuple[str, str, bytes, Callable[[np.ndarray, int], bytes]]:
    """RawImage written by steer_torchrl's own encoder (what the Recorder uses)."""
    cache: dict[tuple, bytes] = {}

    def enc(f: np.ndarray, t: int) -> bytes:
        prefix = cache.setdefault(f.shape, raw_image_prefix(f.shape[0], f.shape[1]))
        return encode_raw_image(f, t, prefix)

    return "foxglove.RawImage", "protobuf", raw_image_descriptor_set(), enc


def bench(
    name: str, option, compression: CompressionType, frames: list, chunk: int, repeat: int
) -> None:
    """Write ``frames`` as one MCAP channel ``repeat`` times; print the best and median
    ms/frame (the machine is shared and noisy: the best run is the cost, the rest is noise)
    and MB per 1000 samples."""
    schema_name, encoding, schema, enc = option
    times = []
    for _ in range(repeat):
        buf = io.BytesIO()
        if isinstance(compression, str):  # steer_torchrl's ChunkWriter
            codec, _, level = compression.partition(":")  # e.g. "zstd:3"
            w = ChunkWriter(buf, compression=codec, level=int(level or 1))
        else:  # mcap's own Writer; chunks end only at our flush()
            w = Writer(buf, chunk_size=1 << 40, compression=compression)
        w.start()
        sid = w.register_schema(schema_name, encoding, schema)
        cid = w.register_channel("/screen", "json" if encoding == "jsonschema" else encoding, sid)
        t0 = time.thread_time()  # CPU time: less noisy than wall time here
        for i, f in enumerate(frames):
            t = i * 100_000_000
            w.add_message(cid, log_time=t, publish_time=t, data=enc(f, t), sequence=i)
            if (i + 1) % chunk == 0:
                w.flush()
        w.finish()
        times.append((time.thread_time() - t0) / len(frames) * 1e3)
    size = len(buf.getvalue()) / len(frames) * 1000
    print(f"{name:44s} {min(times):6.3f} ms CPU/frame (median {np.median(times):6.3f})"
          f"  {size / 1e6:7.2f} MB/1000 samples")  # fmt: skip


TRUTH = {"lane_index": 2, "on_road": True, "heading_error": 0.01, "lateral_offset": 0.2,
         "speed": 50.0, "off_road_event": False, "crash_event": False, "wrong_way": False}  # fmt: skip


def _busy(ms: float) -> None:
    """Pure-Python work that holds the GIL, like highway-env's physics and pygame's drawing."""
    end = time.perf_counter() + ms / 1e3
    while time.perf_counter() < end:
        pass


def bench_recorder(frames: list[np.ndarray], step_ms: float, repeat: int) -> None:
    """Frames per second of a fake env step (``step_ms`` of GIL-holding Python + a cv2 road
    render) bare and recording every step (inline and process Recorder), interleaved
    ``repeat`` times, with the CPU time ``add()`` takes in the caller inside that loop (caches
    cold from the env's work, as in real use); then the Recorder alone on ready frames."""
    import os
    import tempfile

    from steer_torchrl.data import Recorder

    def add(rec, i: int, f: np.ndarray) -> None:
        rec.add(f, steer=i % 3, pedal=1, label=1 if i % 2 else -1, truth=TRUTH)

    def run(path: str | None, background: str) -> tuple[float, float]:
        rec = None if path is None else Recorder(path, kind="reward-labels", background=background)
        t0, cpu = time.perf_counter(), 0.0
        for i in range(len(frames)):
            _busy(step_ms)
            f = road_frame(i)
            if rec is not None:
                c = time.thread_time()
                add(rec, i, f)
                cpu += time.thread_time() - c
        if rec is not None:
            rec.close()
        return len(frames) / (time.perf_counter() - t0), cpu / len(frames) * 1e3

    modes = ("inline", "process")
    fps: dict[str, list[tuple[float, float]]] = {"bare": [], **{m: [] for m in modes}}
    alone: dict[str, list[tuple[float, float, float]]] = {m: [] for m in modes}
    with tempfile.TemporaryDirectory() as d:
        path = f"{d}/bench.mcap"
        for _ in range(repeat):
            fps["bare"].append(run(None, "inline"))
            for mode in modes:
                fps[mode].append(run(path, mode))
                rec = Recorder(path, kind="reward-labels", background=mode)
                t0, c0 = time.perf_counter(), time.thread_time()
                for i, f in enumerate(frames):
                    add(rec, i, f)
                t1, c1 = time.perf_counter(), time.thread_time()
                rec.close()
                t2 = time.perf_counter()
                n = len(frames) / 1e3
                alone[mode].append(((t1 - t0) / n, (c1 - c0) / n, (t2 - t0) / n))
        size = os.path.getsize(path) / len(frames) * 1000
    bare = max(f for f, _ in fps["bare"])
    bare_med = np.median([f for f, _ in fps["bare"]])
    print(f"fake env step {1e3 / bare:.2f} ms: best of {repeat}: {bare:.1f} fps bare")
    for mode in modes:
        best = max(f for f, _ in fps[mode])
        med = np.median([f for f, _ in fps[mode]])
        loop_cpu = min(c for _, c in fps[mode])
        wall, cpu, total = (min(x[k] for x in alone[mode]) for k in range(3))
        print(f"  Recorder {mode:10s}: {best:6.1f} fps ({100 * (1 - best / bare):+5.1f}% best,"
              f" {100 * (1 - med / bare_med):+5.1f}% median); add() {loop_cpu:.3f} ms CPU in the"
              f" loop; alone: add() {wall:.3f} ms wall / {cpu:.3f} ms CPU, {total:.3f} ms/sample"
              f" until closed; {size / 1e6:.2f} MB/1000 samples")  # fmt: skip


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=300)
    p.add_argument("--chunk", type=int, default=5, help="samples per chunk")
    p.add_argument("--step-ms", type=float, default=2.0, help="GIL-holding work per fake step")
    p.add_argument("--repeat", type=int, default=5, help="runs per option (best is reported)")
    p.add_argument("--recorder", action="store_true", help="also time steer_torchrl's Recorder")
    p.add_argument("--only-recorder", action="store_true")
    args = p.parse_args()
    frames = [road_frame(i) for i in range(args.samples)]
    C, k = CompressionType, args.chunk
    if not args.only_recorder:
        print(f"{len(frames)} frames {frames[0].shape}, {k} samples per chunk")
        options = [
            ("mcap Writer, protobuf RawImage, none", _pb_raw(), C.NONE),
            ("mcap Writer, protobuf RawImage, lz4", _pb_raw(), C.LZ4),
            ("mcap Writer, protobuf RawImage, zstd 3", _pb_raw(), C.ZSTD),
            ("mcap Writer, PNG CompressedImage level 1", _pb_png(1), C.NONE),
            ("mcap Writer, PNG CompressedImage level 3", _pb_png(3), C.NONE),
            ("mcap Writer, json RawImage base64, lz4", _json_raw(), C.LZ4),
            ("mcap Writer, json RawImage base64, zstd", _json_raw(), C.ZSTD),
            ("ChunkWriter, hand-encoded RawImage, none", _hand_raw(), "none"),
            ("ChunkWriter, hand-encoded RawImage, lz4", _hand_raw(), "lz4"),
            ("ChunkWriter, hand-encoded RawImage, zstd 3", _hand_raw(), "zstd:3"),
            ("ChunkWriter, hand-encoded RawImage, zstd 1 (ours)", _hand_raw(), "zstd:1"),
        ]
        for name, option, compression in options:
            bench(name, option, compression, frames, k, args.repeat)
    if args.recorder or args.only_recorder:
        bench_recorder(frames, args.step_ms, args.repeat)


if __name__ == "__main__":
    main()
