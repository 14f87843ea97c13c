# The actor fleet: one pod per actor host, each running `actor --count 2` (the replica count is
# the number of hosts). A StatefulSet rather than a Deployment because every host needs its own
# range of actor ids (and seeds): pod k runs actors 2k and 2k+1 via --host-index from the pod
# index label. Across pods transitions travel over gRPC (shared memory only works within a host).
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pedreg-actors
  namespace: pedreg
  labels:
    app.kubernetes.io/name: pedreg-actors
    app.kubernetes.io/part-of: pedreg
spec:
  serviceName: pedreg-actors
  replicas: 4
  podManagementPolicy: Parallel
  selector:
    matchLabels:
      app.kubernetes.io/name: pedreg-actors
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pedreg-actors
        app.kubernetes.io/part-of: pedreg
    spec:
      terminationGracePeriodSeconds: 10
      containers:
        - name: actor
          image: pedreg:latest
          command: ["/usr/local/bin/actor"]
          args: ["--count", "2", "--transport", "grpc", "--learner", "http://pedreg-learner:50051"]
          env:
            - name: PEDREG_HOST_INDEX
              valueFrom:
                fieldRef:
                  fieldPath: metadata.labels['apps.kubernetes.io/pod-index']
            - name: PEDREG_ACTOR_TOKEN
              valueFrom:
                secretKeyRef: {name: pedreg-tokens, key: actor-token}
          # The supervisor restarts its own actor processes; the pod restarts only if it dies.
          livenessProbe:
            exec:
              command: ["/bin/sh", "-c", "pgrep -f 'actor worker' >/dev/null"]
            initialDelaySeconds: 60
            periodSeconds: 20
          # Measured (BENCHMARKS.md, "Memory footprint"): supervisor 114 MiB + 157 MiB per
          # worker process (peak), 428 MiB for --count 2; one CPU per worker.
          resources:
            requests:
              cpu: "2"
              memory: 512Mi
            limits:
              memory: 1Gi
---
# Headless: gives the actor pods their stable identities; nothing connects to actors.
apiVersion: v1
kind: Service
metadata:
  name: pedreg-actors
  namespace: pedreg
  labels:
    app.kubernetes.io/name: pedreg-actors
    app.kubernetes.io/part-of: pedreg
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: pedreg-actors
  ports:
    - name: none
      port: 9
      protocol: TCP
