"""conv_dtype=auto: bf16 only where the CPU has bf16 units and a probe measures it faster."""

from __future__ import annotations

import json

from steer_torchrl.models.precision import BF16_FLAGS, cpu_bf16_flags, resolve_conv_dtype
from steer_torchrl.pipeline import load_recipe
from steer_torchrl.rl import RLConfig


def test_without_bf16_units_auto_is_float32_and_probes_nothing(tmp_path):
    cache = tmp_path / "precision.json"
    assert resolve_conv_dtype("auto", flags=set(), cache=cache) == "float32"
    assert not cache.exists()  # no probe ran


def test_explicit_choices_are_kept(tmp_path):
    for choice in ("float32", "bfloat16"):
        assert resolve_conv_dtype(choice, flags=set(), cache=tmp_path / "c.json") == choice


def test_with_bf16_units_the_probe_decides_once_and_is_cached(tmp_path):
    cache = tmp_path / "precision.json"
    first = resolve_conv_dtype("auto", flags={"amx_bf16"}, cache=cache)
    (verdict,) = json.loads(cache.read_text()).values()
    assert first == verdict["conv_dtype"] in ("float32", "bfloat16")
    assert (verdict["bf16_speedup"] >= 1.1) == (first == "bfloat16")
    # The cached verdict is used from now on: edit it and the next call follows it.
    key = next(iter(json.loads(cache.read_text())))
    cache.write_text(json.dumps({key: {"conv_dtype": "float32", "bf16_speedup": 0.2}}))
    assert resolve_conv_dtype("auto", flags={"amx_bf16"}, cache=cache) == "float32"


def test_the_stage_and_the_recipe_hold_the_resolved_choice():
    expected = resolve_conv_dtype("auto")
    assert RLConfig().conv_dtype == expected in ("float32", "bfloat16")
    assert load_recipe("quickstart").rl.conv_dtype == expected  # in config.yaml and the hash
    assert load_recipe("paper").rl.conv_dtype == "float32"  # the paper's numerics, pinned
    if not cpu_bf16_flags():
        assert expected == "float32"
    assert cpu_bf16_flags() <= BF16_FLAGS
