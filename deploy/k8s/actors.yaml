# The actor fleet: replicas is the number of actor hosts (pods); each runs `actor --count N`.
# Across pods transitions travel over gRPC (shared memory only works within one host).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pedreg-actors
  namespace: pedreg
  labels:
    app.kubernetes.io/name: pedreg-actors
    app.kubernetes.io/part-of: pedreg
spec:
  replicas: 4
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
            - name: PEDREG_ACTOR_TOKEN
              valueFrom:
                secretKeyRef: {name: pedreg-tokens, key: actor-token}
          # The supervisor restarts its own actor processes; the pod restarts only if it dies.
          livenessProbe:
            exec:
              command: ["/bin/sh", "-c", "pgrep -f 'actor worker' >/dev/null"]
            initialDelaySeconds: 60
            periodSeconds: 20
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
