apiVersion: v1
kind: Namespace
metadata:
  name: pedreg
  labels:
    app.kubernetes.io/part-of: pedreg
