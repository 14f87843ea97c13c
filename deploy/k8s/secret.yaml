# Tokens: replace both values before applying (kubectl create secret generic pedreg-tokens
# --from-literal=actor-token=... --from-literal=robot-token=... -n pedreg is the usual way).
apiVersion: v1
kind: Secret
metadata:
  name: pedreg-tokens
  namespace: pedreg
type: Opaque
stringData:
  actor-token: "replace-me-actor-token"
  robot-token: "replace-me-robot-token"
