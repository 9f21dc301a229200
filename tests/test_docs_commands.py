"""Every shell command of README.md and docs/*.md runs, so that the docs stay true.

A command is a line of a ```bash block (a trailing backslash continues it; whole-line comments
are skipped). A command that needs what CI lacks ends with a visible comment and is counted,
not run: ``# manual: <why>`` (a person at the keyboard, an X display, a GPU), or
``# tested: tests/<file>.py`` where another test runs it at a tiny budget. The rest run in one
fresh directory, in document order (README first, then docs/ by name), so that a command may
use what one before it wrote:

- ``steer-torchrl run ...``: the README's main job, ``run quickstart``, runs at the tiny budget
  ``TINY`` (every stage and the report, in seconds); every other ``run`` is checked by ``show``
  with the same arguments, which composes the recipe and builds and validates every stage's
  settings, as ``run`` does before its first stage, in a second rather than minutes;
- any other ``steer-torchrl ...`` command runs as written, in this process;
- the README's set-up chain (``python3 -m venv .venv && . .venv/bin/activate && pip install
  ... && CMD``): ``.ci/run`` makes that venv and installs; here CMD runs, as above;
- ``python -m pytest ...`` is this suite, counted, not run;
- any other command runs in bash as written, with this interpreter first on ``PATH``.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import runpy
import shlex
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: The quickstart at a tiny budget (tests/test_report.py's, one arm): every stage and the report.
TINY = [
    "record.demos_frames=160",
    "record.reward_frames=120",
    "record.safety_frames=120",
    "stage.imitation.epochs=1",
    "stage.reward.epochs=1",
    "stage.safety.epochs=1",
    "stage.imitation.block_len=30",
    "stage.reward.block_len=30",
    "stage.safety.block_len=30",
    "stage.eval_seconds=2",
    "stage.eval_runs=1",
    "rl.arms=[il_safety]",
    "rl.frames=20",
    "rl.epoch_frames=10",
    "rl.frames_per_batch=10",
    "rl.checkpoint_frames=10",
    "rl.policy_eval_frames=10",
    "rl.learning_starts=10",
    "rl.batch_size=4",
    "rl.target_update_interval=5",
    "rl.p_reward_seconds=2",
    "dagger.rounds=1",
    "dagger.frames=40",
    "dagger.epochs=1",
    "report_video_steps=12",
]

SETUP = re.compile(r"^python3 -m venv \.venv && \. \.venv/bin/activate && pip install -e \S+ && ")
MARKER = re.compile(r"\s#\s*(manual|tested):\s*(\S.*)$")
SHELL = set("|&;<>$`*?(){}")  # what only bash can run


def test_the_readme_stays_a_front_door_and_every_link_resolves():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150  # the reference is docs/
    for doc in [*DOCS, ROOT / "BENCHMARKS.md"]:
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" not in target:
                assert (doc.parent / target).exists(), f"{doc.name}: no {target}"


def _unquoted(command: str) -> str:
    """``command`` with its quoted strings blanked, each character kept in place."""
    return re.sub(r"'[^']*'|\"[^\"]*\"", lambda m: " " * len(m.group()), command)


def _needs_bash(command: str) -> bool:
    """Shell syntax outside quotes: pipes, chains, substitutions, globs, variables."""
    return bool(SHELL.intersection(_unquoted(command)))


@dataclass
class Command:
    doc: str
    line: int
    text: str
    marker: tuple[str, str] | None = None


def documented_commands(path: Path) -> list[Command]:
    """The commands of ``path``'s ```bash blocks, with their ``# manual:``/``# tested:`` marks."""
    commands, block, pending = [], False, None
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if line.startswith("```"):
            block = line == "```bash"
            continue
        if not block or (pending is None and (not line or line.startswith("#"))):
            continue
        if pending is None:
            pending = Command(path.relative_to(ROOT).as_posix(), number, "")
        pending.text += line
        if line.endswith("\\"):
            pending.text = pending.text[:-1] + " "
            continue
        mark = MARKER.search(pending.text)
        if mark:
            pending.marker = (mark.group(1), mark.group(2).strip())
            pending.text = pending.text[: mark.start()].rstrip()
        comment = re.search(r"\s#\s.*$", _unquoted(pending.text))  # a remark for the reader
        if comment:
            pending.text = pending.text[: comment.start()].rstrip()
        commands.append(pending)
        pending = None
    return commands


ALL = [c for doc in DOCS for c in documented_commands(doc)]


def test_the_docs_mark_their_commands():
    """Each page with a command has its ```bash block; each marker says why, or where."""
    assert len(ALL) >= 30, "the bash blocks were not found"
    for c in ALL:
        if c.marker and c.marker[0] == "tested":
            test = ROOT / c.marker[1]
            assert test.is_file(), f"{c.doc}:{c.line}: no {c.marker[1]}"
            script = c.text.split()[1]
            assert Path(script).name in test.read_text(), f"{c.doc}:{c.line}: {test} never runs it"
        elif c.marker:
            assert len(c.marker[1]) > 3, f"{c.doc}:{c.line}: say what it needs"


def _in_process(run, argv0: str, args: list[str]) -> tuple[int, str]:
    """``run()`` with ``sys.argv`` set, its output captured: no interpreter to start, no torch
    to import again (a subprocess would spend most of its seconds there)."""
    out, argv = io.StringIO(), sys.argv
    sys.argv = [argv0, *args]
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
            code = run() or 0
    except SystemExit as exit_:  # argparse's --help and --version
        code = exit_.code or 0
    finally:
        sys.argv = argv
    return code, out.getvalue()


def _cli(argv: list[str]) -> tuple[int, str]:
    from steer_torchrl.cli import main

    return _in_process(lambda: main(argv), "steer-torchrl", argv)


def _python(args: list[str]) -> tuple[int, str]:
    """``python -m MODULE ...`` or ``python SCRIPT ...``, run as ``__main__`` in this process."""
    if args[0] == "-m":
        return _in_process(
            lambda: runpy.run_module(args[1], run_name="__main__", alter_sys=True) and 0,
            args[1],
            args[2:],
        )
    return _in_process(
        lambda: runpy.run_path(args[0], run_name="__main__") and 0, args[0], args[1:]
    )


def _run(command: str, cwd: Path) -> tuple[int, str]:
    command = SETUP.sub("", command)
    if not _needs_bash(command) and command.startswith("python ") and " -c " not in command:
        return _python(shlex.split(command)[1:])
    if not _needs_bash(command) and command.startswith("steer-torchrl"):
        argv = shlex.split(command)[1:]
        if argv[:1] == ["run"]:
            if argv == ["run", "quickstart"]:  # the README's main job
                return _cli([*argv, *TINY, "--quiet"])
            argv = ["show", *[a for a in argv[1:] if a != "--quiet"]]
            if "--from" in argv:
                del argv[argv.index("--from") : argv.index("--from") + 2]
        return _cli(argv)
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    done = subprocess.run(
        ["bash", "-c", command], cwd=cwd, env=env, capture_output=True, text=True, timeout=300
    )
    return done.returncode, done.stdout + done.stderr


def test_every_documented_command_runs(tmp_path, monkeypatch):
    for name in ("examples", "tools"):  # the commands run from the repository's root
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)
    monkeypatch.syspath_prepend(str(ROOT))
    ran, marked, suite, failed, seconds = 0, 0, 0, [], {}
    for c in ALL:
        if c.marker:
            marked += 1
            continue
        if c.text.startswith("python -m pytest"):
            suite += 1
            continue
        start = time.perf_counter()
        code, out = _run(c.text, tmp_path)
        seconds[f"{c.doc}:{c.line}"] = time.perf_counter() - start
        ran += 1
        if code != 0:
            failed.append(f"{c.doc}:{c.line}: `{c.text}` exited {code}:\n{out[-2000:]}")
    slowest = sorted(seconds.items(), key=lambda kv: -kv[1])[:4]
    print(
        f"docs commands: {ran} ran in {sum(seconds.values()):.0f} s (slowest: "
        + ", ".join(f"{k} {v:.1f} s" for k, v in slowest)
        + f"), {marked} marked manual or tested elsewhere, {suite} the suite itself"
    )
    assert not failed, "\n\n".join(failed)
    assert ran + marked + suite == len(ALL) and ran >= 20
    assert (tmp_path / "runs" / "quickstart" / "report" / "report.md").is_file()
