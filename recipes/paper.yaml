# The paper's experiment design: data of the paper's sizes, epochs of 15 000 frames, the four
# arms, the 20%-data reward ablation and the unsupervised stage (use stage.use_encoder=true|false).
defaults:
  - run_schema
  - /env: county
  - /model: paper
  - /stage: paper
  - /instructor: scripted
  - /collector: sync
  - /logger: csv
  - _self_

description: the paper's design at its data sizes (70k demos, 30k reward labels); hours on a CPU
stages: [record_demos, unsupervised, imitation, dagger, evaluate_policy, record_reward, reward_induction, reward_ablation, record_safety, safety, rl]
record:
  demos_frames: 70000
  reward_frames: 30000
  safety_frames: 20000
rl:
  arms: [random, il, il_safety, random_safety]
  ablation_arm: il_safety
  frames: 3500000
  epoch_frames: 15000
  p_reward_seconds: 1500
