"""The packages of the wheel (pyproject.toml holds the rest of the metadata).

The recipes (``recipes/``) and their config groups (``conf/``) live at the top of the
repository, beside ``steer_torchrl/``; the wheel carries them inside the package, as
``steer_torchrl/recipes`` and ``steer_torchrl/conf``, so that an installed package finds them
with ``importlib.resources`` (``steer_torchrl.pipeline.builtin_recipe_dirs``). ``.ci/wheel``
builds the wheel and checks that, from outside the repository.
"""

from setuptools import find_packages, setup

setup(
    packages=[
        *find_packages(include=["steer_torchrl", "steer_torchrl.*"]),
        "steer_torchrl.recipes",
        "steer_torchrl.conf",
    ],  # fmt: skip
    package_dir={"steer_torchrl.recipes": "recipes", "steer_torchrl.conf": "conf"},
)
