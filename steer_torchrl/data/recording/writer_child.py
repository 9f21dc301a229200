"""The writer process of ``Recorder(background="process")``: compresses and writes the chunks.

It runs as a separate Python (``python -c BOOTSTRAP``, see :mod:`.writer_process`) that imports
only this module, :mod:`.mcap_writer` and :mod:`steer_torchrl.processes` (no torch, no numpy, so
that it starts quickly). What it gets:

- the recording file, already holding the header, schemas and channels, as an inherited fd,
  with the :meth:`ChunkWriter.state` of the parent's writer, so it goes on writing the same file;
- a ring of ``slots`` frame slots, an inherited memfd (shared memory) the parent copies each
  frame into;
- a pipe of messages, each ``<u32 length>`` + a pickle: ``("init", ...)``, ``("frame", ...)``
  when the frame size is known, one tuple per sample (its frame is in slot ``i % slots``) and
  ``("close", ...)``;
- a bell: the parent rings it once a chunk (and before it waits for a slot, and to close); only
  then does the child read the messages, so it is not woken at every sample. The bell is an
  eventfd where there is one (Linux), else a byte on the bell pipe; the bell pipe also tells the
  child that the parent is gone (it reads end-of-file);
- a pipe back, on which it says it is ready (``R``), acknowledges each sample once its chunk is
  on disk and its slot may be reused (``.``), a clean close (``D``), or reports an error
  (``!`` + the error) before exiting with status 1; after each write it also signals an eventfd
  (where there is one), which a waiting parent sleeps on instead of the pipe.

On Linux the child dies with its parent (``PR_SET_PDEATHSIG``: SIGKILL), so that the file of a
killed recording does not change any more once the recording process is gone. Elsewhere, when
the parent dies (the bell pipe reads end-of-file, or the process is re-parented), the child
reads the messages still in the pipe, writes those samples as a last complete chunk and exits.
Either way the file has no footer and reads as a recording cut short. SIGINT, SIGTERM and SIGHUP
are ignored, and the child runs in its own session: a Ctrl-C or a signal to the parent's process
group reaches only the parent, whose ``close`` (or death) decides the child's end.
"""

from __future__ import annotations

import json
import mmap
import os
import pickle
import select
import signal
import struct
import sys
import traceback

from ...processes import die_with_parent
from .mcap_writer import ChunkWriter, raw_image_head

HEAD = struct.Struct("<I")  # the length of each message on the pipe
ACK, READY, DONE, ERROR = b".", b"R", b"D", b"!"


class _ParentGone(Exception):
    pass


class _Child:
    def __init__(self, fds: list[int], ppid: int) -> None:
        self.msg_fd, self.bell_fd, self.ack_fd, file_fd, self.ring_fd = fds[:5]
        self.event_fd, self.ack_event_fd = fds[5:]
        self.ppid = ppid
        os.set_blocking(self.msg_fd, False)
        self.file = os.fdopen(file_fd, "wb")  # the parent's file description: at its end
        self.buf = bytearray()
        self.parent_alive = True  # whether the parent may still send
        self.acks_to_parent = True  # whether the parent still reads the acknowledgements
        self.unacked = 0  # samples written to the chunk in progress
        self.writer: ChunkWriter | None = None
        self.ring: memoryview | None = None

    def message(self):
        """The next message; raises _ParentGone when the parent is gone and all is read.

        Messages are read only when the parent rings the bell (once a chunk): a sleeping
        reader of the message pipe would be woken, and the parent preempted, at every sample.
        """
        while True:
            if len(self.buf) >= 4:
                (n,) = HEAD.unpack_from(self.buf)
                if len(self.buf) >= 4 + n:
                    msg = pickle.loads(self.buf[4 : 4 + n])
                    del self.buf[: 4 + n]
                    return msg
            try:
                data = os.read(self.msg_fd, 1 << 16)
            except BlockingIOError:
                data = None
            if data:
                self.buf += data
                continue
            if data == b"" or not self.parent_alive:  # closed, or drained after the parent died
                raise _ParentGone
            # a message begun: wait for its rest; else for the bell
            fds = [self.bell_fd] + ([self.event_fd] if self.event_fd >= 0 else [])
            ready, _, _ = select.select(fds + [self.msg_fd] if self.buf else fds, [], [], 1.0)
            if not ready:  # the pipes may be held open by a fork of the dead parent
                self.parent_alive = os.getppid() == self.ppid
                continue
            if self.event_fd in ready:
                os.eventfd_read(self.event_fd)
            if self.bell_fd in ready and not os.read(self.bell_fd, 1 << 12):
                self.parent_alive = False  # the parent is gone: read what it sent

    def send(self, data: bytes) -> None:
        if self.acks_to_parent:
            try:
                os.write(self.ack_fd, data)
                if self.ack_event_fd >= 0:  # wakes the parent if it waits (not "sync")
                    os.eventfd_write(self.ack_event_fd, 1)
            except BrokenPipeError:  # the parent died: go on writing what is in the pipe
                self.acks_to_parent = False

    def run(self) -> int:
        try:
            while True:
                msg = self.message()
                if type(msg[0]) is int:
                    self.sample(*msg)
                elif msg[0] == "init":
                    _, state, self.ids, self.chunk_samples, self.slots = msg
                    self.writer = ChunkWriter.resume(self.file, state)
                    self.send(READY)
                elif msg[0] == "frame":
                    _, self.nbytes, self.prefix, name, meta = msg
                    size = max(1, self.slots * self.nbytes)  # as the parent sized it
                    self.ring = memoryview(mmap.mmap(self.ring_fd, size, access=mmap.ACCESS_READ))
                    self.writer.add_metadata(name, meta)
                elif msg[0] == "close":
                    for name, meta in msg[1]:
                        self.writer.add_metadata(name, meta)
                    self.writer.finish()
                    self.file.close()
                    self.send(DONE)
                    return 0
        except _ParentGone:  # keep what was handed over: one last complete chunk
            if self.writer is not None:
                self.writer.flush()
            self.file.close()
            return 0

    def sample(self, i, t, pub, steer, pedal, label, truth, episode) -> None:
        w, ids = self.writer, self.ids
        if episode is not None:
            w.add_message(ids["episode"], t, json.dumps(episode).encode(), pub, i)
        start = (i % self.slots) * self.nbytes
        pixels = self.ring[start : start + self.nbytes]
        image = (raw_image_head(t, self.nbytes, self.prefix), pixels)
        w.add_message(ids["screen"], t, image, pub, i)
        w.add_message(ids["keys"], t, b'{"steer":%d,"pedal":%d}' % (steer, pedal), pub, i)
        w.add_message(ids["truth"], t, json.dumps(truth).encode(), pub, i)
        if label is not None:
            w.add_message(ids["label"], t, b'{"label":%d}' % label, pub, i)
        self.unacked += 1
        if (i + 1) % self.chunk_samples == 0:
            w.flush()  # finish the chunk and hand it to the OS: it survives SIGKILL
            self.send(ACK * self.unacked)  # only now may the parent reuse these slots
            self.unacked = 0


def main(argv: list[str]) -> int:
    """Entry point: ``argv`` = the fds of the message pipe, the bell pipe, the acknowledgement
    pipe, the file, the ring, the bell's eventfd and the acknowledgements' eventfd (-1: none),
    then the parent's pid."""
    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        signal.signal(sig, signal.SIG_IGN)
    if hasattr(os, "SCHED_BATCH"):
        try:  # a batch task does not preempt the recording process when the bell wakes it
            os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
        except OSError:
            pass
    *fds, ppid = map(int, argv)
    # Linux: killed with the parent, so nothing is written to the file after its death (a reader
    # of a killed recording's file finds it as it will stay); a parent that died before that
    # took hold handed nothing over: exit 0. Elsewhere the child notices the parent's death on
    # the bell pipe and writes what it was handed before it exits.
    die_with_parent(ppid, exit_code=0)
    try:
        return _Child(fds, ppid).run()
    except BaseException as e:
        report(fds[2], e)
        if fds[6] >= 0:
            os.eventfd_write(fds[6], 1)
        return 1


def report(ack_fd: int, e: BaseException) -> None:
    """Tell the parent what went wrong: ``!``, the error's repr, a newline, the traceback."""
    text = f"{e!r}\n{''.join(traceback.format_exception(e))[-16000:]}"
    try:
        os.write(ack_fd, ERROR + text.encode(errors="replace"))
    except OSError:
        pass


if __name__ == "__main__":  # pragma: no cover (started through writer_process.BOOTSTRAP)
    sys.exit(main(sys.argv[1:]))
