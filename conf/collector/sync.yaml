# In-process: TorchRL's Collector steps one env in the learner's process (the default).
backend: sync
num_collectors: 1
worker_threads: 1
learner_threads: null  # the updates' threads (BENCHMARKS.md, "The goals against a fair SB3"); null: rl.threads
