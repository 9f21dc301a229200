"""WriterProcess: hand a recording's samples to a writer process through shared memory.

Used by ``Recorder(background="process")``. In the recording process each sample costs one copy
of the frame into a slot of a shared-memory ring and one small pickled message on a pipe; the
writer process (:mod:`.writer_child`) compresses and writes the chunks on another core, with its
own GIL. Measured: ``BENCHMARKS.md``, "Recording overhead".

Design choices (each measured, see BENCHMARKS.md):

- The child is a fresh interpreter started with :class:`subprocess.Popen` (fork + exec, as the
  ``spawn`` start method does, so a parent holding torch's threads is safe), running a bootstrap
  that imports only :mod:`.writer_child`, :mod:`.mcap_writer` and :mod:`steer_torchrl.processes`:
  not ``steer_torchrl`` (whose ``data`` package imports torch) and not the parent's ``__main__``
  (which ``multiprocessing``'s spawn would re-import), so it starts quickly. The constructor waits
  for it, so that a child that cannot start fails there and its start-up does not compete with
  the recording.
- The shared memory is an anonymous ``memfd`` (an unlinked temporary file where there is none)
  passed to the child as an inherited fd, like the recording file and the three pipes: nothing
  is named (no ``multiprocessing.shared_memory`` resource tracker), so nothing is left behind,
  whoever is killed.
- Wake-ups: a reader blocked on the message pipe would be woken at every sample and, on a busy
  machine, run on the caller's core at once (wake-up preemption), taking time from the
  recording loop at every sample. So the child sleeps on a bell the caller rings once a chunk,
  and runs as ``SCHED_BATCH`` (a batch task never preempts on wake-up). The bell is an eventfd,
  not a pipe: a pipe's wake-up is a "sync" one, which makes Linux queue the woken child on the
  caller's own CPU (the frame rates with each: BENCHMARKS.md). Likewise the caller, when it
  must wait for a free slot, sleeps on an eventfd (and a pidfd, for the child's exit) rather
  than on the acknowledgement pipe. The child is started in its own session, so that a Ctrl-C
  or a kill of the caller's process group leaves it to finish the file (and, under Linux's
  autogroup scheduling, its CPU time is accounted to its own group, not the caller's).
- The ring has ``2 * chunk_samples`` slots: the caller fills one chunk while the child writes
  the other. The child acknowledges a chunk's slots only once the chunk is on disk, and the
  caller waits for a free slot, so at most ``2 * chunk_samples`` samples (one second) are ever
  not on disk: what a SIGKILL loses. On Linux the child dies with the caller's process
  (``PR_SET_PDEATHSIG``, see :mod:`.writer_child`), so a killed recording's file is final as
  soon as the recording process is gone; :func:`_spawn` starts the child from a long-lived
  thread, as that signal follows the thread that started it.
- Errors in the child (a full disk, ...) come back on the acknowledgement pipe and are raised in
  the caller, as :class:`WriterProcessError` with the child's traceback as a note, by the next
  ``put`` that waits for a slot (within ``2 * chunk_samples`` samples) or by ``close``; a child
  that dies without a word is reported with its exit status. ``close`` always reaps it.
"""

from __future__ import annotations

import mmap
import os
import pickle
import queue
import select
import subprocess
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from .mcap_writer import ChunkWriter
from .writer_child import ACK, DONE, ERROR, HEAD, READY

_RECORDING_DIR = Path(__file__).resolve().parent

# Runs in the child: stand-in packages, so that only writer_child, mcap_writer and processes
# are imported.
BOOTSTRAP = """\
import os, sys, types
try:
    packages = ("steer_torchrl", "steer_torchrl.data", "steer_torchrl.data.recording")
    for name, path in zip(packages, sys.argv[1:4]):
        module = types.ModuleType(name)
        module.__path__ = [path]
        sys.modules[name] = module
    from steer_torchrl.data.recording.writer_child import main
except BaseException as e:
    os.write(int(sys.argv[6]), b"!" + repr(e).encode() + b", while starting")
    os._exit(1)
os._exit(main(sys.argv[4:]))  # no interpreter teardown: close() waits for this exit
"""


_EVENTFD = hasattr(os, "eventfd")  # Linux, Python >= 3.10
_PIPE_SAFE = 16384  # bytes a pipe surely holds (Linux: 64 KiB) without a reader


def _spawn(*args: Any, **kwargs: Any) -> subprocess.Popen:
    """``subprocess.Popen`` from a thread that lives as long as the process.

    The child asks Linux to SIGKILL it when its parent dies (``PR_SET_PDEATHSIG``), and Linux
    means the parent *thread*: a Recorder opened in a short-lived thread would lose its writer
    when that thread ends. So children are started from the main thread, or else from one
    daemon thread kept for that.
    """
    if threading.current_thread() is threading.main_thread():
        return subprocess.Popen(*args, **kwargs)
    global _spawner
    with _spawner_lock:
        if _spawner is None:
            _spawner = queue.SimpleQueue()
            threading.Thread(target=_serve_spawns, args=(_spawner,), daemon=True).start()
    done: queue.SimpleQueue = queue.SimpleQueue()
    _spawner.put((args, kwargs, done))
    ok, result = done.get()
    if not ok:
        raise result
    return result


def _serve_spawns(requests: queue.SimpleQueue) -> None:
    while True:
        args, kwargs, done = requests.get()
        try:
            done.put((True, subprocess.Popen(*args, **kwargs)))
        except BaseException as e:
            done.put((False, e))


_spawner: queue.SimpleQueue | None = None
_spawner_lock = threading.Lock()


class WriterProcessError(RuntimeError):
    """The writer process failed; the message says how (its traceback is in ``__notes__``)."""


class WriterProcess:
    """Own a writer process that continues ``writer``'s file (see the module docstring).

    Args:
        file: the recording file, open, holding everything ``writer`` wrote (flushed); the
            caller may close it once this returns.
        writer: the :class:`ChunkWriter` that wrote it so far; not to be used afterwards.
        ids: channel ids by role: ``screen``, ``keys``, ``truth``, ``label``, ``episode``.
        chunk_samples: samples per chunk; the ring has twice as many slots.
    """

    def __init__(
        self, file: Any, writer: ChunkWriter, ids: dict[str, int], chunk_samples: int
    ) -> None:
        self.chunk_samples = chunk_samples
        self.slots = 2 * chunk_samples  # one chunk written while the next one is filled
        self.error: WriterProcessError | None = None
        self._in_flight = 0  # samples handed over and not yet acknowledged (= on disk)
        self._unrung = 0  # bytes sent since the bell last rang
        self._ready = self._done = False
        self._ring: np.ndarray | None = None
        self._mm: mmap.mmap | None = None
        self._tmp = None
        self._pidfd = -1
        state = writer.state()
        if hasattr(os, "memfd_create"):
            self._ring_fd = os.memfd_create("steer-torchrl-recorder-ring")
        else:  # e.g. macOS: an unlinked temporary file does the same
            self._tmp = tempfile.TemporaryFile()  # noqa: SIM115 (closed in _release)
            self._ring_fd = self._tmp.fileno()
        msg_r, self._msg_w = os.pipe()
        bell_r, self._bell_w = os.pipe()
        self._ack_r, ack_w = os.pipe()
        self._event = os.eventfd(0) if _EVENTFD else -1  # the bell; else a byte on bell_w
        self._ack_event = os.eventfd(0) if _EVENTFD else -1  # wakes us when acks arrive
        fds = (msg_r, bell_r, ack_w, file.fileno(), self._ring_fd)
        fds += tuple(fd for fd in (self._event, self._ack_event) if fd >= 0)
        try:
            self._proc = _spawn(
                [sys.executable, "-c", BOOTSTRAP]
                + [
                    str(d)
                    for d in (_RECORDING_DIR.parents[1], _RECORDING_DIR.parent, _RECORDING_DIR)
                ]
                + [str(fd) for fd in fds[:5]]
                + [str(self._event), str(self._ack_event), str(os.getpid())],
                pass_fds=fds,
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,
                start_new_session=True,  # see the module docstring
            )
        except BaseException:
            for fd in (msg_r, bell_r, ack_w, self._msg_w, self._bell_w, self._ack_r):
                os.close(fd)
            for fd in (self._event, self._ack_event):
                if fd >= 0:
                    os.close(fd)
            self._close_ring()
            raise
        for fd in (msg_r, bell_r, ack_w):
            os.close(fd)
        os.set_blocking(self._ack_r, False)
        self._wait_fds = [self._ack_r]  # what _read_acks waits on
        if self._ack_event >= 0 and hasattr(os, "pidfd_open"):
            try:  # a pipe wakes its reader "sync": onto the writer's CPU; an eventfd does not
                self._pidfd = os.pidfd_open(self._proc.pid)
                self._wait_fds = [self._ack_event, self._pidfd]
            except OSError:
                pass
        try:  # wait until it runs: a child that cannot start fails the constructor
            self._send(("init", state, ids, chunk_samples, self.slots))
            self._ring_bell()
            self._read_acks(until=lambda: self._ready)
        except BaseException:
            self.kill()
            raise

    @property
    def pid(self) -> int:
        """The writer process's id."""
        return self._proc.pid

    def set_frame(self, shape: tuple[int, ...], prefix: bytes, name: str, meta: dict) -> None:
        """Size the ring for frames of ``shape``; the child writes metadata ``name`` first."""
        nbytes = int(np.prod(shape))
        size = max(1, self.slots * nbytes)  # mmap refuses 0 bytes
        os.ftruncate(self._ring_fd, size)
        self._mm = mmap.mmap(self._ring_fd, size)
        ring = np.frombuffer(self._mm, np.uint8, count=self.slots * nbytes)
        self._ring = ring.reshape(self.slots, *shape)
        self._send(("frame", nbytes, prefix, name, meta))

    def put(self, frame: np.ndarray, item: tuple) -> None:
        """Hand over sample ``item`` (its index first) with its frame; waits for a free slot."""
        if self.error is not None:
            raise self.error
        if self._in_flight >= self.slots:
            self._ring_bell()
            self._read_acks(until=lambda: self._in_flight < self.slots)
        np.copyto(self._ring[item[0] % self.slots], frame)
        self._send(item)
        self._in_flight += 1
        if (item[0] + 1) % self.chunk_samples == 0:
            self._ring_bell()

    def close(self, metadata: list[tuple[str, dict]]) -> None:
        """Write ``metadata`` records, the summary section and the footer; reap the child."""
        try:
            if self.error is None:
                self._send(("close", metadata))
                self._ring_bell()
                self._read_acks(until=lambda: self._done)
        finally:
            self._release()
        if self.error is not None:
            raise self.error

    def kill(self) -> None:
        """Stop the child at once (the file is left as it is) and reap it."""
        if self._proc.poll() is None:
            self._proc.kill()
        self._release()

    def _send(self, msg: Any) -> None:
        data = pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL)
        view = memoryview(HEAD.pack(len(data)) + data)
        if self._unrung + len(view) > _PIPE_SAFE:  # the child reads only when the bell rings:
            self._ring_bell()  # ring it before the pipe can fill up
        try:
            while view:
                n = os.write(self._msg_w, view)
                view = view[n:]
                self._unrung += n
        except BrokenPipeError:  # the child is gone: say why
            self._fail()

    def _ring_bell(self) -> None:
        """Wake the child: it reads the messages sent so far."""
        try:
            if self._event >= 0:
                os.eventfd_write(self._event, 1)
            else:
                os.write(self._bell_w, b"\0")
        except BrokenPipeError:
            self._fail()
        self._unrung = 0

    def _read_acks(self, until) -> None:
        while not until():
            try:
                data = os.read(self._ack_r, 1 << 16)
            except BlockingIOError:
                ready, _, _ = select.select(self._wait_fds, [], [], 1.0)
                if self._ack_event in ready:
                    os.eventfd_read(self._ack_event)
                continue
            if not data:
                self._fail()
            acks, err, text = data.partition(ERROR)
            self._in_flight -= acks.count(ACK)
            self._ready = self._ready or READY in acks
            self._done = self._done or DONE in acks
            if err:
                self._fail(text)

    def _fail(self, text: bytes = b"") -> None:
        """Collect the child's report (until its pipe closes), reap it, raise the error."""
        os.set_blocking(self._ack_r, True)
        rest = b""
        while chunk := os.read(self._ack_r, 1 << 16):
            rest += chunk
        if not text:  # not yet parsed (we came from a broken pipe): acks, then "!" + report
            rest = rest.partition(ERROR)[2]
        text += rest
        status = self._proc.wait()
        if text:
            first, _, trace = text.decode(errors="replace").partition("\n")
            error = WriterProcessError(f"the writer process failed: {first}")
            if trace:
                error.add_note(f"in the writer process (pid {self._proc.pid}):\n{trace}")
        else:
            how = f"was killed by signal {-status}" if status < 0 else f"exited ({status})"
            error = WriterProcessError(f"the writer process {how} without a report")
        self.error = error
        raise error

    def _release(self) -> None:
        for fd in (
            self._msg_w,
            self._bell_w,
            self._ack_r,
            self._event,
            self._ack_event,
            self._pidfd,
        ):
            if fd >= 0:
                os.close(fd)
        self._msg_w = self._bell_w = self._ack_r = self._event = self._ack_event = -1
        self._pidfd = -1
        if self._proc.poll() is None:
            try:  # the pipe is closed: a healthy child writes its last chunk and exits
                self._proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait()
        self._close_ring()

    def _close_ring(self) -> None:
        self._ring = None
        if self._mm is not None:
            try:
                self._mm.close()
            except BufferError:  # a view of a slot is still alive (e.g. in a traceback):
                pass  # the mapping goes with the last reference
            self._mm = None
        if self._tmp is not None:
            self._tmp.close()
        elif self._ring_fd >= 0:
            os.close(self._ring_fd)
        self._ring_fd = -1
