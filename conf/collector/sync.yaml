# TorchRL's Collector, in-process.
backend: sync
num_collectors: 1
