# Stage 5 (the paper's RL stage, arm il_safety) on TorchRL's DQNTrainer, in TorchRL's own config
# schema: TorchRL's groups and configs, with our parts registered in them
# (steer_torchrl.torchrl_configs.register: env/steer_game, transform/steer_*, ...).
#
#   python examples/torchrl_trainer/train.py                          # runs/quickstart's P, R, S
#   python examples/torchrl_trainer/train.py paths.run=$PWD/runs/paper stage5.frames=30000
#
# Other arms: il (no safety module) keeps the arbiter for the policy-evaluation phase with
# safety_arbiter.threshold=-.inf; random_safety: models.qvalue_model.policy=null
# trainer_hooks.policy_evaluation.frames=0 stage5.policy_eval_frames=0.

defaults:
  # The env: the game, then the agent's side of the screen, as our own stage 5 builds it.
  - env@training_env: transformed_env
  - env@training_env.base_env: steer_game
  - transform@training_env.transform: compose
  - transform@cruise_control: steer_cruise_control
  - transform@restart_detector: steer_restart_detector
  - transform@preprocess: steer_preprocess
  - transform@speed_indicator_mask: steer_speed_indicator_mask
  - transform@frame_pair: steer_frame_pair
  - transform@safety_arbiter: steer_safety_arbiter
  - transform@init_tracker: init_tracker
  # R: scored on each collected batch by a hook (or put it in the env's transforms instead).
  - transform@learned_reward: steer_learned_reward
  - model@models.qvalue_model: steer_paper_q
  - collector@collector: sync
  - replay_buffer@replay_buffer: steer_frame_pair
  - loss@loss: dqn
  - target_net_updater@target_net_updater: hard
  - optimizer@optimizer: adam
  - logger@logger: csv
  - hook@trainer_hooks.score_reward: steer_score_reward
  - hook@trainer_hooks.policy_evaluation: steer_policy_evaluation
  - hook@trainer_hooks.metrics: steer_stage5_metrics
  - trainer@trainer: dqn
  - _self_

# The networks of stages 2-4 (a recipe's run directory: steer-torchrl run quickstart).
paths:
  run: ${hydra:runtime.cwd}/runs/quickstart
  policy: ${paths.run}/imitation/policy.pt
  reward: ${paths.run}/reward_induction/reward.pt
  safety: ${paths.run}/safety/safety.pt

# RLConfig's budget (paper: 3.5 M frames, 15 000-frame epochs).
stage5:
  arm: il_safety
  frames: 3_500_000
  epoch_frames: 15_000
  policy_eval_frames: 5_000

training_env:
  base_env:
    track: county
  transform:
    transforms:
      - ${cruise_control}
      - ${restart_detector}
      - ${preprocess}
      - ${speed_indicator_mask}
      - ${frame_pair}
      - ${safety_arbiter}  # after CruiseControl: its inverse (the key P presses) runs first
      - ${init_tracker}
      - ${exclude_pixels}

restart_detector:
  decision_hz: ${training_env.base_env.decision_hz}
speed_indicator_mask:
  screen_size: ["${training_env.base_env.height}", "${training_env.base_env.width}"]
safety_arbiter:
  safety: ${paths.safety}
  policy: ${paths.policy}
  threshold: null  # stage 4's, from safety.pt
exclude_pixels:  # the screen is read by now; it would triple the collector's batches
  # (not TorchRL's transform/exclude: its exclude_keys is no keyword of ExcludeTransform)
  _target_: torchrl.envs.ExcludeTransform
  _args_: [pixels]
learned_reward:
  path: ${paths.reward}

models:
  qvalue_model:
    policy: ${paths.policy}  # IL initialisation: P's trunk, head from U[-1e-3, 1e-3]

# One env, one worker: the frame-pair replay holds one stream. 40 frames and 10 updates a
# batch: one update per 4 frames (RLConfig.utd = 0.25).
collector:
  create_env_fn: ${training_env}
  frames_per_batch: 40
  total_frames: ${stage5.frames}
  init_random_frames: 0
  _partial_: true

replay_buffer:
  capacity: 5000  # the paper's 5000 most recent frames, one uint8 screen a slot
  gap: ${frame_pair.gap}
  batch_size: 32
  reuse_sample_buffer: true  # each sample is consumed by one update before the next

loss:
  _partial_: true  # the trainer passes Q: one Q, acting and learning
  value_network: null
  loss_function: l2
  delay_value: true
  double_dqn: true
  action_space: one-hot
  gamma: 0.9

target_net_updater:
  # theta~ <- theta every 1000 updates, as stage 5 (HardUpdate copies on the step after)
  value_network_update_interval: 999

optimizer:
  lr: 1e-4
  eps: 1e-8  # torch's Adam default, as our stage 5 (TorchRL's AdamConfig says 1e-4)

logger:
  exp_name: stage5_dqn_trainer
  log_dir: torchrl_logs

trainer_hooks:
  score_reward:
    reward: ${learned_reward}
  policy_evaluation:
    frames: ${stage5.policy_eval_frames}
  metrics:
    epoch_frames: ${stage5.epoch_frames}
    policy_eval_frames: ${stage5.policy_eval_frames}
    policy: ${paths.policy}
    arm: ${stage5.arm}

trainer:
  collector: ${collector}
  optimizer: ${optimizer}
  replay_buffer: ${replay_buffer}
  target_net_updater: ${target_net_updater}
  loss_module: ${loss}
  value_network: ${models.qvalue_model}
  logger: ${logger}
  total_frames: ${collector.total_frames}
  frame_skip: 1
  optim_steps_per_batch: 10
  clip_grad_norm: false  # the paper clips nothing (with clip_norm set, TorchRL would clip values)
  clip_norm: null
  eps_init: 0.05  # the paper's constant epsilon
  eps_end: 0.05
  annealing_num_steps: 1
  progress_bar: true
  seed: 0
  log_interval: 1000
  save_trainer_interval: 100_000
  save_trainer_file: null
  hooks:
    - ${trainer_hooks.score_reward}
    - ${trainer_hooks.policy_evaluation}
    - ${trainer_hooks.metrics}  # after score_reward: its avg_reward is R's

hydra:
  job:
    chdir: true
