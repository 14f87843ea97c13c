# The learner's TOML configuration, overlaid on the preset named on its command line (see
# `learner serve --help` for every key and its default). Tokens come from the Secret.
apiVersion: v1
kind: ConfigMap
metadata:
  name: pedreg-learner-config
  namespace: pedreg
data:
  learner.toml: |
    [server]
    listen = "0.0.0.0:50051"

    [train]
    # The learner pod has its 2 CPUs to itself (the cpu preset's 1 thread is for sharing cores
    # with actors on one machine).
    threads = 2

    [output]
    dir = "/var/lib/pedreg/run"
    prometheus_listen = "0.0.0.0:9464"

    [replay_source]
    # Actors run in other pods: transitions arrive over gRPC only.
    shm = false
