# Ray actors, one Collector each: a local Ray instance, or a cluster named by ray_address.
backend: ray
num_collectors: 2
worker_threads: 1
ray_address: null          # null: RAY_ADDRESS, else the last cluster started here, else a new local one;
                           # "local": always a new local instance; "auto": the running cluster or fail;
                           # "HOST:6379": a cluster's head (learner on a node); "ray://HOST:10001": Ray Client
                           # (weights go over gloo from the learner: its host must be reachable from the nodes)
ray_num_cpus: null         # CPUs of a new local instance (null: all); leave null for a cluster
ray_sync: false            # false: one worker's batch, first ready first; true: a slice of each, [W, T/W]
ray_worker_cpus: 1.0       # CPUs each collector actor reserves
ray_worker_memory_mb: null # memory each actor reserves (null: none)
ray_worker_resources: {}   # Ray custom resources each actor reserves (amounts > 0), e.g. {collector_node: 1}:
                           # only nodes started with ray start --resources='{"collector_node": N}' take actors
ray_init: {}               # more ray.init arguments, e.g. runtime_env: {working_dir: ., env_vars: {...}}
