# In-process: TorchRL's Collector steps one env in the learner's process (the default).
backend: sync
num_collectors: 1
