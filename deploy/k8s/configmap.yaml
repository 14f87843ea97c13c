# The learner's TOML configuration (see `learner serve --help` and learner/presets/).
apiVersion: v1
kind: ConfigMap
metadata:
  name: pedreg-learner-config
  namespace: pedreg
data:
  learner.toml: |
    preset = "cpu"
    listen = "0.0.0.0:50051"
    checkpoint_dir = "/var/lib/pedreg/checkpoints"
