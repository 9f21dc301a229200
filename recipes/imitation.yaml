# Stage 2 alone: record (or bring) demonstrations and train the policy P.
defaults:
  - run_schema
  - /env: county
  - /model: paper
  - /stage: quick
  - _self_

description: record demonstrations and train the imitation policy P only
stages: [record_demos, imitation, evaluate_policy]
