# Every stage on tiny budgets: the README's main job (its time: BENCHMARKS.md, "The quickstart").
defaults:
  - run_schema
  - /env: county
  - /model: paper
  - /stage: quick
  - /instructor: scripted
  - /collector: sync
  - /logger: csv
  - _self_

description: every stage of the paper on tiny budgets, county track, scripted instructor
stages: [record_demos, imitation, dagger, evaluate_policy, record_reward, reward_induction, record_safety, safety, rl]
dagger: {rounds: 2, frames: 1000, epochs: 2}
record:
  demos_frames: 3000
  reward_frames: 1500
  safety_frames: 1500
stage:
  imitation: {epochs: 3}
  reward: {epochs: 3}
  safety: {epochs: 3}
  eval_seconds: 30
rl:
  arms: [random, il, il_safety, random_safety]
  frames: 400
  epoch_frames: 200
  policy_eval_frames: 100
  learning_starts: 100
  checkpoint_frames: 200
  target_update_interval: 50
  p_reward_seconds: 30
