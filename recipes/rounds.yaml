# Stages 3 and 5 repeated (paper section 1: they "can be iteratively repeated"), on the
# quickstart's tiny budgets: round 1 is the quickstart; in round 2 the instructor labels the
# states round 1's IL + Safety agent visits, R is retrained on both rounds' labels and the
# arms train again.
defaults:
  - quickstart
  - _self_

description: quickstart with stages 3 and 5 repeated for a second round, labelling the states round 1's agent visits
rounds: 2
rounds_arm: il_safety
