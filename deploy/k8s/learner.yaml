# One learner: the replay is embedded, checkpoints and replay snapshots live on the volume.
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pedreg-learner
  namespace: pedreg
  labels:
    app.kubernetes.io/name: pedreg-learner
    app.kubernetes.io/part-of: pedreg
spec:
  serviceName: pedreg-learner
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: pedreg-learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pedreg-learner
        app.kubernetes.io/part-of: pedreg
    spec:
      terminationGracePeriodSeconds: 60  # time to write the checkpoint on SIGTERM
      containers:
        - name: learner
          image: pedreg:latest
          command: ["/usr/local/bin/learner"]
          args: ["serve", "--preset", "cpu", "--config", "/etc/pedreg/learner.toml", "--resume"]
          env:
            - name: PEDREG_ACTOR_TOKEN
              valueFrom:
                secretKeyRef: {name: pedreg-tokens, key: actor-token}
            - name: PEDREG_ROBOT_TOKEN
              valueFrom:
                secretKeyRef: {name: pedreg-tokens, key: robot-token}
          ports:
            - name: grpc
              containerPort: 50051
              protocol: TCP
          readinessProbe:
            grpc:
              port: 50051
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 10
            failureThreshold: 6
          # Measured (BENCHMARKS.md, "Memory footprint"): 312 MiB RSS at 76 000 transitions of
          # the cpu preset, 1.1 KiB more per transition, so about 340 MiB with the full
          # 100 000-transition replay; requests leave room for checkpoint writes.
          resources:
            requests:
              cpu: "2"
              memory: 1Gi
            limits:
              memory: 2Gi
          volumeMounts:
            - name: config
              mountPath: /etc/pedreg
              readOnly: true
            - name: state
              mountPath: /var/lib/pedreg
      volumes:
        - name: config
          configMap:
            name: pedreg-learner-config
  volumeClaimTemplates:
    - metadata:
        name: state
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 20Gi
---
apiVersion: v1
kind: Service
metadata:
  name: pedreg-learner
  namespace: pedreg
  labels:
    app.kubernetes.io/name: pedreg-learner
    app.kubernetes.io/part-of: pedreg
spec:
  selector:
    app.kubernetes.io/name: pedreg-learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
