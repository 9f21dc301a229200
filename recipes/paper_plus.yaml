# The paper plus what this project measured to help here (docs/recipes.md, "Additions to the paper"):
# - DAgger after behavioural cloning (Ross et al. 2011): P drives, the scripted instructor's
#   keys correct it, P retrains on demonstrations + corrections (replaces P downstream);
# - DQfD's large-margin loss during policy evaluation (Hester et al. 2018), margin 0.8, so that
#   Q still ranks P's key first when it takes over from P;
# - the frozen-trunk fast path (rl.frozen_layers=4): Q's conv blocks stay P's after the
#   hand-off, the replay stores their features, the learner trains FC100 and the head. 5.4x the
#   frames per hour of the full network on 2 cores, and no worse per frame at 6 000 frames x 3
#   seeds (BENCHMARKS.md, "The frozen-trunk fast path"). results/table1/paper_plus predates it
#   (frozen_layers=0);
# - P as an anchor for Q's greedy step after the hand-off, in acting and in the TD target's
#   argmax: Q(s, a) + 3 log P(a|s) (rl.anchor_beta=3). It came in as a threshold
#   (rl.anchor_tau=0.8: only the keys to which P gives at least 0.8 of its top probability,
#   discrete BCQ), which removed the collapse at the hand-off (BENCHMARKS.md, "Stage 5 against
#   its teacher"). With the 3-step returns below, 3 log P in its place is better on every seed
#   of IL + Safety (+0.113 +- 0.043 R, 5 seeds) and keeps the hand-off clean; log P at weight
#   1 gains as much but brings back accidents after the hand-off (BENCHMARKS.md, "P's
#   log-probability in place of the anchor's threshold"). results/table1/paper_plus predates
#   both;
# - S's unsafe labels looking ahead (stage.safety_lookahead=5: a state is unsafe where an unsafe
#   label follows within 5 decisions): S warns 95% of Random + Safety's accidents 5 decisions
#   ahead (the paper's labels: 68%) and IL + Safety is not harmed (BENCHMARKS.md, "A safety
#   module that looks ahead"). Alone it did not halve the accidents;
# - P's lapses while DAgger records corrections (dagger.lapses=0.05, DART): the best P measured
#   on those networks (2 plain rounds, then 2 with lapses), no accident on its 17 starts; alone
#   not separated from plain rounds (BENCHMARKS.md, "A P that recovers");
# - a Q that pays for hand-overs (rl.takeover_cost=5: Q's key that hands the car to the safety
#   module costs 5, Saunders et al. 2018): with the two above, Random + Safety has 37% of
#   Random's accidents, and IL + Safety drives exactly as without it on the 3 seeds run both
#   ways (BENCHMARKS.md, "What limits the safety module"). These three came in together: the
#   final runs have all three (BENCHMARKS.md, "The final runs: paper_plus with every survivor");
# - 3-step returns in the fast path's memory (rl.n_step=3, DQfD's and Rainbow's): the one
#   candidate of the hand-off screen that separated from the recipe without it on IL + Safety
#   (BENCHMARKS.md, "The candidates still unscreened, on the final runs' networks"). Needs the
#   fast path (rl.frozen_layers > 0) and a restart that is not a penalty (the default).
# Everything else is recipe `paper`.
defaults:
  - paper
  - _self_

description: the paper plus DAgger with lapses, DQfD's margin in policy evaluation, P as an anchor for Q's greedy step, the frozen-trunk fast path, S's labels looking ahead, a cost on hand-overs to S and 3-step returns (the additions measured to help)
stages: [record_demos, imitation, dagger, evaluate_policy, record_reward, reward_induction, reward_ablation, record_safety, safety, rl]
dagger: {rounds: 2, frames: 5000, epochs: 3, lapses: 0.05}
stage:
  safety_lookahead: 5
rl:
  pe_margin: 0.8
  frozen_layers: 4
  anchor_beta: 3.0
  takeover_cost: 5.0
  n_step: 3
