# Metrics to Weights & Biases as well (WANDB_MODE=offline keeps it local): pip install 'steer-torchrl[wandb]'.
kind: wandb
