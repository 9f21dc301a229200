# Every stage on tiny budgets: the README's main job (about 10 minutes on 2 cores).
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
stages: [record_demos, imitation, evaluate_policy, record_reward, reward_induction, record_safety, safety]
record:
  demos_frames: 3000
  reward_frames: 2000
  safety_frames: 2000
