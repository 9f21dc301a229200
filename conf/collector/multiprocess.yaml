# Local worker processes in lock step: each batch is a slice from every worker, stacked [W, T/W].
backend: multiprocess
num_collectors: 2
worker_threads: 1      # torch threads per worker: batch-1 inference is fastest single-threaded
learner_threads: null  # the updates' threads; null: torch's count minus the workers (at least 1)
