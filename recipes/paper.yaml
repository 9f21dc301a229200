# The paper as the paper ran it (Hilleli & El-Yaniv): its data sizes, its settings, nothing added.
# Where the paper leaves a choice open, the choice is ours and says so:
# - restarts (stuck: the HUD reads 0; WRONG WAY) end an episode as a truncation (rl.restart:
#   truncate, the default): the target bootstraps from s'. The paper says only that the game was
#   restarted, not how its DQN treated the restart.
# - the safety data's size (record.safety_frames), the batch size, learning rate, update ratio,
#   target-update interval, when learning starts and the policy-evaluation length (RLConfig).
# - the physics rate: 100 Hz, so that the paper's 70 ms latency is seven whole physics steps.
# The unsupervised stage (stage 1) was proposed by the paper but not run: add it with
# `stages=[record_demos,unsupervised,imitation,...] stage.use_encoder=true`.
# The additions that work better here (DAgger, DQfD's margin) are in recipe `paper_plus`.
defaults:
  - run_schema
  - /env: county
  - /model: paper
  - /stage: paper
  - /instructor: scripted
  - /collector: sync
  - /logger: csv
  - _self_

description: the paper as it ran (behavioural cloning, 70 ms latency, 3 tracks for P and S, County for R and RL, float32); days on a CPU
stages: [record_demos, imitation, evaluate_policy, record_reward, reward_induction, reward_ablation, record_safety, safety, rl]
env:
  game:
    latency_ms: 70  # "the agent must always act under 70 ms latency"; the previous key stays pressed
    sim_hz: 100
record:
  tracks: [county, imola, nurburgring]  # demonstrations and safety data; reward labels on County
  demos_frames: 70000  # paper: ~70 000 demonstration samples
  reward_frames: 30000  # paper: "approximately 30,000 new samples"
  safety_frames: 20000  # not in the paper
rl:
  arms: [random, il, il_safety, random_safety]
  ablation_arm: il_safety
  frames: 3500000  # "a total of 3.5 million frames"
  epoch_frames: 15000
  pe_margin: 0.0  # the paper's loss alone during policy evaluation
  conv_dtype: float32  # the paper's numerics
  restart: truncate
  p_reward_seconds: 1500
