"""The paper's networks: the CNN and its heads, TensorDict wrappers, IL initialisation.

Examples:
    >>> from steer_torchrl.models import PaperCNN, init_q_from_policy, make_qvalue_module
    >>> p, q = PaperCNN(head="policy"), PaperCNN(head="q")
    >>> copied = init_q_from_policy(q, p)
    >>> make_qvalue_module(q).in_keys
    ['observation']
"""

from steer_torchrl.models.autoencoder import ConvAutoencoder
from steer_torchrl.models.cnn import (
    CNNConfig,
    Head,
    PaperCNN,
    conv_output_shape,
    feature_shape,
    network_input,
)
from steer_torchrl.models.frozen_trunk import FrozenTrunk
from steer_torchrl.models.fused import FusedCNNs
from steer_torchrl.models.init import (
    POLICY_EVALUATION_LAYERS,
    TRUNK_LAYERS,
    freeze_all_but,
    init_from,
    init_q_from_policy,
    policy_evaluation_parameters,
)
from steer_torchrl.models.modules import (
    ACTION_NAMES,
    FEATURES_KEY,
    OBSERVATION_KEY,
    FromFeatures,
    action_spec,
    make_policy_module,
    make_qvalue_module,
    make_reward_module,
    make_safety_module,
)

__all__ = [
    "ACTION_NAMES",
    "FEATURES_KEY",
    "OBSERVATION_KEY",
    "POLICY_EVALUATION_LAYERS",
    "TRUNK_LAYERS",
    "CNNConfig",
    "ConvAutoencoder",
    "FromFeatures",
    "FrozenTrunk",
    "FusedCNNs",
    "Head",
    "PaperCNN",
    "action_spec",
    "conv_output_shape",
    "feature_shape",
    "freeze_all_but",
    "init_from",
    "init_q_from_policy",
    "make_policy_module",
    "make_qvalue_module",
    "make_reward_module",
    "make_safety_module",
    "network_input",
    "policy_evaluation_parameters",
]
