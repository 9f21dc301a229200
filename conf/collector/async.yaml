# Local worker processes, first ready first served: each batch [T] comes from one worker.
backend: async
num_collectors: 2
worker_threads: 1      # torch threads per worker: batch-1 inference is fastest single-threaded
learner_threads: null  # the updates' threads; null: torch's count minus the workers (at least 1)
