# Metrics to TensorBoard as well (logs/ under the run): pip install 'steer-torchrl[tensorboard]'.
kind: tensorboard
