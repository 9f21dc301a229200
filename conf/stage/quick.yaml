# Tiny budgets: every stage runs in about a minute on 2 cores.
imitation: {epochs: 4, batch_size: 32, lr: 0.002}
reward: {epochs: 4, batch_size: 32, lr: 0.002}
safety: {epochs: 4, batch_size: 32, lr: 0.002}
unsupervised: {epochs: 1, batch_size: 32, lr: 0.001, select: neg_loss}
eval_seconds: 60
eval_runs: 2
