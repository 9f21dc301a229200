"""The package as users get it: recipes found inside it, their own recipe directories,
``python -m steer_torchrl`` and ``--version`` (`.ci/wheel` installs the
wheel into a fresh venv and runs it from outside the repository)."""

import importlib.metadata
import os
import subprocess
import sys
from pathlib import Path

import pytest

import steer_torchrl
from steer_torchrl.cli import main
from steer_torchrl.pipeline import (
    RECIPES_ENV_VAR,
    RecipeError,
    builtin_recipe_dirs,
    list_recipes,
    load_recipe,
)

MINE = """\
defaults:
  - run_schema
  - /env: imola
  - /model: paper
  - /stage: quick
  - /instructor: scripted
  - /collector: three_workers
  - /logger: csv
  - _self_
description: {description}
stages: [record_demos, imitation]
"""


@pytest.fixture
def user_dir(tmp_path):
    """A user's recipe directory: a recipe of its own, one shadowing ``quickstart``, a group."""
    d = tmp_path / "my_recipes"
    (d / "collector").mkdir(parents=True)
    (d / "mine.yaml").write_text(MINE.format(description="my own recipe"))
    (d / "quickstart.yaml").write_text(MINE.format(description="my quickstart"))
    (d / "collector" / "three_workers.yaml").write_text("backend: async\nnum_collectors: 3\n")
    return d


def test_builtin_recipes_are_inside_the_package():
    # from this checkout: the repository's recipes/ and conf/ (.ci/wheel checks the wheel's,
    # inside the package)
    recipes, conf = builtin_recipe_dirs()
    root = Path(steer_torchrl.__file__).resolve().parents[1]
    assert (recipes, conf) == (root / "recipes", root / "conf")
    assert {"quickstart", "paper", "imitation", "rounds"} <= set(list_recipes())
    assert (recipes / "quickstart.yaml").is_file() and not list(conf.glob("*.yaml"))
    assert (conf / "collector" / "sync.yaml").is_file()
    assert (root / "steer_torchrl" / "py.typed").is_file()  # PEP 561: the hints are public


def test_a_users_directory_adds_and_shadows_recipes_and_groups(user_dir, capsys):
    recipes = list_recipes([user_dir])
    assert recipes["mine"] == "my own recipe" and recipes["quickstart"] == "my quickstart"
    assert list_recipes()["quickstart"] != "my quickstart"  # only where the directory is given
    cfg = load_recipe("mine", recipe_dirs=[user_dir])
    assert cfg.env.game.track == "imola"  # a built-in group, from the user's recipe
    assert (cfg.collector.backend, cfg.collector.num_collectors) == ("async", 3)  # the user's
    # The user's group file is there for a built-in recipe too.
    cfg = load_recipe("paper", ["collector=three_workers"], [user_dir])
    assert cfg.collector.num_collectors == 3
    assert main(["list", "--recipes", str(user_dir)]) == 0
    out = capsys.readouterr().out
    assert f"[{user_dir.resolve() / 'mine.yaml'}]" in out  # where a user's recipe comes from
    assert main(["show", "mine", "--recipes", str(user_dir)]) == 0
    assert "num_collectors: 3" in capsys.readouterr().out


def test_the_environment_variable_adds_directories(user_dir, tmp_path, monkeypatch):
    other = tmp_path / "other"
    other.mkdir()
    (other / "theirs.yaml").write_text(MINE.format(description="theirs"))
    monkeypatch.setenv(RECIPES_ENV_VAR, os.pathsep.join([str(other), str(user_dir)]))
    assert {"mine", "theirs"} <= set(list_recipes())
    # `theirs` lives in another directory than the group it names; the search path has both.
    assert load_recipe("theirs").collector.num_collectors == 3


@pytest.mark.parametrize("where", ["flag", "env"])
def test_a_missing_recipe_directory_is_one_line_and_exit_2(where, tmp_path, monkeypatch, capsys):
    missing = tmp_path / "nope"
    if where == "env":
        monkeypatch.setenv(RECIPES_ENV_VAR, str(missing))
        args = ["list"]
    else:
        args = ["list", "--recipes", str(missing)]
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    source = "--recipes" if where == "flag" else f"${RECIPES_ENV_VAR}"
    assert len(err) == 1 and f"{str(missing)!r} (from {source}) is not a directory" in err[0]
    with pytest.raises(RecipeError):
        list_recipes([missing] if where == "flag" else [])


def test_python_dash_m_and_version_name_the_installed_version(tmp_path):
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl", "--version"],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == f"steer-torchrl {steer_torchrl.__version__}"
    # One version: the distribution's metadata is read from the same attribute.
    assert importlib.metadata.version("steer-torchrl") == steer_torchrl.__version__
    res = subprocess.run(
        [sys.executable, "-m", "steer_torchrl", "list"],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert res.returncode == 0 and "quickstart" in res.stdout, res.stderr
