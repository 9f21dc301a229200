"""Every shell command of README.md and docs/*.md runs, so that the docs stay true.

A command is a line of a ```bash block (a trailing backslash continues it; whole-line comments
are skipped). A command that needs what CI lacks ends with a visible comment and is counted,
not run: ``# manual: <why>`` (a person at the keyboard, an X display, a GPU), or
``# tested: tests/<file>.py`` where another test runs it at a tiny budget. The rest run in one
fresh directory: README's first, in order, then each page of docs/ in order, two pages at a
time, so that a command may use what README's or its own page's earlier commands wrote.

Each runs in its own subprocess, in bash, with this interpreter's ``bin/`` first on ``PATH``
(its ``python`` and the ``steer-torchrl`` it installed), as a reader would type it, except:

- ``steer-torchrl run ...``: the README's main job, ``run quickstart``, runs at the tiny budget
  ``TINY`` (every stage and the report, about a minute); every other ``run`` is checked by
  ``show`` with the same arguments, which composes the recipe and builds and validates every
  stage's settings, as ``run`` does before its first stage, in seconds rather than minutes;
- a plain ``steer-torchrl show ...`` (the docs' own, and those of ``run``) runs in this
  process, through the CLI's ``main``, one at a time: the same code as the console script
  after its imports, which cost ~5 s of CPU a process (torch, tensordict, highway-env) and
  ~80 s over the docs' 16 of them. The console script itself is run by the other commands;
- the README's set-up chain (``python3 -m venv .venv && . .venv/bin/activate && pip install
  ... && CMD``): ``.ci/run`` makes that venv and installs; here CMD runs, as above;
- ``python -m pytest ...`` is this suite, counted, not run (README's is ``.ci/run``'s);
- a command a page repeats runs once.
"""

from __future__ import annotations

import contextlib
import io
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

from conftest import TINY_SUPERVISED

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]

#: The quickstart at a tiny budget (tests/test_report.py's, one arm): every stage and the report.
TINY = [
    *TINY_SUPERVISED,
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
TIMEOUT_S = 600  # one command
SHELL = set("|&;<>$`*?(){}")  # what only bash can run


def _anchors(page: Path) -> set[str]:
    """GitHub's anchors of ``page``'s headings: lower case, punctuation dropped, spaces as -."""
    heads = re.findall(
        r"^#+\s+(.+?)\s*$", re.sub(r"```.*?```", "", page.read_text(), flags=re.S), re.M
    )
    return {re.sub(r"[^\w\- ]", "", h.lower()).replace(" ", "-") for h in heads}


def test_the_readme_stays_a_front_door_and_every_link_resolves():
    assert len((ROOT / "README.md").read_text().splitlines()) <= 150  # the reference is docs/
    for doc in [*DOCS, ROOT / "BENCHMARKS.md"]:
        for target, anchor in re.findall(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)", doc.read_text()):
            if "://" in target:
                continue
            page = doc.parent / target if target else doc
            assert page.exists(), f"{doc.name}: no {target}"
            if anchor and page.suffix == ".md":
                assert anchor in _anchors(page), f"{doc.name}: no #{anchor} in {page.name}"


def test_the_readme_tests_as_ci_does():
    """README's test commands are ``.ci/run``'s: the suite, then the Ray, fault
    and cluster tests."""
    readme = [c.text for c in documented_commands(ROOT / "README.md")]
    ci = [line.strip() for line in (ROOT / ".ci" / "run").read_text().splitlines()
          if line.startswith("python -m pytest")]  # fmt: skip
    assert ci and ci[0] == "python -m pytest -q" and all(c in readme for c in ci), (ci, readme)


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


def _as_run(command: str) -> str:
    """What the test runs for ``command``: the command itself, except for ``run``'s budgets."""
    command = SETUP.sub("", command)
    if _needs_bash(command) or not command.startswith("steer-torchrl run "):
        return command
    argv = shlex.split(command)
    if argv == ["steer-torchrl", "run", "quickstart"]:  # the README's main job
        return shlex.join([*argv, *TINY, "--quiet"])
    argv = ["steer-torchrl", "show", *[a for a in argv[2:] if a != "--quiet"]]
    if "--from" in argv:
        del argv[argv.index("--from") : argv.index("--from") + 2]
    return shlex.join(argv)


_IN_PROCESS = threading.Lock()  # main() prints to sys.stdout: one at a time


def _show_in_process(command: str) -> tuple[int, str, float] | None:
    """``steer-torchrl show ...`` through :func:`steer_torchrl.cli.main` in this process (the
    test's working directory is the commands' own), or ``None`` for any other command."""
    if _needs_bash(command) or not command.startswith("steer-torchrl show "):
        return None
    from steer_torchrl.cli import main

    out = io.StringIO()
    with _IN_PROCESS, contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        start = time.process_time()
        try:
            code = main(shlex.split(command)[1:])
        except SystemExit as err:  # argparse's exits
            code = err.code if isinstance(err.code, int) else 1
        return code, out.getvalue(), time.process_time() - start


def _run(command: str, cwd: Path) -> tuple[int, str, float]:
    """``command`` in bash, in a subprocess, this interpreter's ``bin/`` first on ``PATH`` (its
    ``python`` and ``steer-torchrl``); the exit code, the output and the CPU seconds it took."""
    env = {**os.environ, "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.Popen(
        ["bash", "-c", command],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    timer = threading.Timer(TIMEOUT_S, os.killpg, (proc.pid, signal.SIGKILL))
    timer.start()
    out = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)  # the usage of it and all it waited for
    timer.cancel()
    proc.returncode = os.waitstatus_to_exitcode(status)
    proc.stdout.close()
    return proc.returncode, out, usage.ru_utime + usage.ru_stime


def test_every_documented_command_runs(tmp_path, monkeypatch):
    """README's commands first, in order (its main job makes ``runs/quickstart``); then each
    page of docs/ in order, two pages at a time (the commands are mostly single-threaded
    interpreter start-ups and imports; a page's commands may use what the page's earlier ones
    wrote, or README's, never another page's)."""
    for name in ("examples", "tools"):  # the commands run from the repository's root
        (tmp_path / name).symlink_to(ROOT / name)
    monkeypatch.chdir(tmp_path)  # the in-process shows' working directory: the commands' own
    pages: dict[str, list[Command]] = {}
    for c in ALL:
        pages.setdefault(c.doc, []).append(c)
    counts = {"marked": 0, "suite": 0, "repeats": 0}
    failed, times, claimed, lock = [], [], set(), threading.Lock()

    def run_page(commands: list[Command]) -> None:
        for c in commands:
            command = _as_run(c.text)
            with lock:
                kind = (
                    "marked"
                    if c.marker
                    else "suite"
                    if c.text.startswith("python -m pytest")
                    else "repeats"
                    if command in claimed
                    else None
                )
                if kind:  # a repeat of a command another page ran: it passes or fails there
                    counts[kind] += 1
                    continue
                claimed.add(command)
            start = time.perf_counter()
            code, out, cpu = _show_in_process(command) or _run(command, tmp_path)
            with lock:
                times.append((time.perf_counter() - start, cpu, f"{c.doc}:{c.line}"))
                if code != 0:
                    failed.append(f"{c.doc}:{c.line}: `{command}` exited {code}:\n{out[-2000:]}")

    start = time.perf_counter()
    run_page(pages.pop("README.md"))
    with ThreadPoolExecutor(max_workers=2) as pool:
        list(pool.map(run_page, pages.values()))
    wall, cpu = time.perf_counter() - start, sum(t[1] for t in times)
    print(
        f"\ndocs commands: {len(times)} ran in {wall:.0f} s wall, {cpu:.0f} s CPU; "
        f"{counts['marked']} marked manual or tested elsewhere, {counts['suite']} the suite itself, "
        f"{counts['repeats']} repeats. Per command (wall s, CPU s):"
    )
    for seconds, cpu_s, where in sorted(times, reverse=True):
        print(f"  {seconds:6.1f} {cpu_s:6.1f}  {where}")
    assert not failed, "\n\n".join(failed)
    assert len(times) >= 20 and len(times) + sum(counts.values()) == len(ALL)
    assert (tmp_path / "runs" / "quickstart" / "report" / "report.md").is_file()
