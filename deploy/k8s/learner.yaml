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
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              memory: 8Gi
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
