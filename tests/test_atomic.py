"""atomic_write & co.: the whole new file or the old one, never a temp file left after an error."""

import multiprocessing as mp
import sys

import pytest

from steer_torchrl.atomic import atomic_open, atomic_path, atomic_write, write_json
from steer_torchrl.processes import die_with_parent


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temp(tmp_path):
    path = atomic_write(tmp_path / "a.json", b"old")
    with pytest.raises(RuntimeError), atomic_open(path, "w") as f:
        f.write("half")
        raise RuntimeError("killed mid-write")
    with pytest.raises(RuntimeError), atomic_path(path) as tmp:
        tmp.write_text("half")
        raise RuntimeError
    assert path.read_bytes() == b"old"
    assert [p.name for p in tmp_path.iterdir()] == ["a.json"]


def test_write_json_replaces_and_writes_what_json_cannot_as_str(tmp_path):
    path = tmp_path / "s.json"
    write_json(path, {"n": 1})
    write_json(path, {"where": tmp_path})
    assert path.read_text() == '{\n "where": "' + str(tmp_path) + '"\n}'


@pytest.mark.parametrize("mode", ["a", "r", "r+", "x", "wa"])
def test_atomic_open_only_writes_new_files(tmp_path, mode):
    with pytest.raises(ValueError, match="mode"), atomic_open(tmp_path / "f", mode):
        pass
    assert not (tmp_path / "f").exists()


def _child(queue) -> None:
    queue.put(die_with_parent())


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_die_with_parent_takes_hold_in_a_child_whose_parent_lives():
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    child = ctx.Process(target=_child, args=(queue,))
    child.start()
    assert queue.get(timeout=60) is True
    child.join(60)
    assert child.exitcode == 0
