# The paper plus what this project measured to help here (README, "Additions to the paper"):
# - DAgger after behavioural cloning (Ross et al. 2011): P drives, the scripted instructor's
#   keys correct it, P retrains on demonstrations + corrections (replaces P downstream);
# - DQfD's large-margin loss during policy evaluation (Hester et al. 2018), margin 0.8, so that
#   Q still ranks P's key first when it takes over from P.
# Everything else is recipe `paper`.
defaults:
  - paper
  - _self_

description: the paper plus DAgger and DQfD's margin in policy evaluation (the additions measured to help)
stages: [record_demos, imitation, dagger, evaluate_policy, record_reward, reward_induction, reward_ablation, record_safety, safety, rl]
dagger: {rounds: 2, frames: 5000, epochs: 3}
rl:
  pe_margin: 0.8
