"""The ``device`` setting: one for training, the learner, batched R and acting; CPU here."""

import pytest
import torch

from steer_torchrl import cli
from steer_torchrl.devices import DeviceError, check_device, module_device, resolve_device
from steer_torchrl.models import PaperCNN
from steer_torchrl.pipeline import load_recipe
from steer_torchrl.rl import RLConfig
from steer_torchrl.stages.fit import TrainConfig
from steer_torchrl.transforms import LearnedReward

HAS_GPU = torch.cuda.is_available()


def test_auto_is_the_gpu_where_there_is_one_else_the_cpu():
    assert resolve_device("auto") == torch.device("cuda" if HAS_GPU else "cpu")
    assert resolve_device("cpu") == torch.device("cpu")


def test_cuda_without_a_gpu_is_a_user_error_naming_the_fix():
    if HAS_GPU:
        assert resolve_device("cuda").type == "cuda"
        return
    with pytest.raises(DeviceError, match="sees no GPU.*device=auto or device=cpu"):
        resolve_device("cuda")


@pytest.mark.parametrize("bad", ["tpu", "gpu", "cpu:0", "cuda:x", ""])
def test_a_name_that_is_not_a_device_is_refused(bad):
    with pytest.raises(DeviceError, match="device must be one of"):
        check_device(bad)
    with pytest.raises(ValueError, match="device must be one of"):
        TrainConfig(device=bad)
    with pytest.raises(ValueError, match="device must be one of"):
        RLConfig(device=bad)


def test_the_recipe_resolves_its_device_once_into_the_config():
    cfg = load_recipe("quickstart")
    assert cfg.device == str(resolve_device("auto"))  # what runs, so what the cache key holds
    assert load_recipe("quickstart", ["device=cpu"]).device == "cpu"


@pytest.mark.parametrize("value", ["tpu", "cuda"])
def test_a_bad_device_in_a_recipe_is_one_line_and_exit_2(value, capsys):
    if value == "cuda" and HAS_GPU:
        value = "cuda:99"  # a GPU this machine has not either
    assert cli.main(["show", "quickstart", f"device={value}"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "device" in err[0], err
    if value == "tpu":  # named as the top-level key, not as a section that reads it
        assert "bad setting in 'device'" in err[0] and "stage." not in err[0]


def test_learned_reward_scores_on_the_networks_device_and_answers_on_the_batchs():
    r = PaperCNN(head="reward").to(resolve_device("auto"))
    obs = torch.randint(0, 256, (3, 6, 144, 192), dtype=torch.uint8)
    out = LearnedReward(r).reward(obs)
    assert out.device == obs.device and out.shape == (3, 1)
    assert module_device(r) == resolve_device("auto")
