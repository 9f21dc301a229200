# The paper's design at full size: longer training, the 20%-data reward ablation, P evaluated on 10 runs of 5 minutes.
imitation: {epochs: 8, batch_size: 32, lr: 0.002}
reward: {epochs: 8, batch_size: 32, lr: 0.002}
safety: {epochs: 8, batch_size: 32, lr: 0.002}
unsupervised: {epochs: 3, batch_size: 32, lr: 0.001, select: neg_loss}
reward_ablation_fraction: 0.2
eval_seconds: 300
eval_runs: 10
