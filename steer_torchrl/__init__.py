"""steer-torchrl: a vision-only agent taught from human supervision, built on TorchRL."""

__version__ = "0.1.0"
