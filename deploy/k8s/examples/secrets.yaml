# The two Secrets the Deployment mounts, as templates: every value is empty, and must stay empty
# here (deploy/k8s-check.sh fails on any committed Secret value and on any PEM private key in the
# repository). This folder is not applied by `kubectl apply -f deploy/k8s/`; create the Secrets
# with kubectl instead, before the Deployment (its pods wait until both exist):
#
#   # TLS: the gRPC port's certificate chain and key (PEM), e.g. from your CA or cert-manager.
#   # The certificate must name what clients dial: dap-planner.<namespace>.svc(.cluster.local),
#   # or the pod addresses' names if clients check each pod.
#   kubectl create secret tls dap-planner-tls --cert=server.crt --key=server.key
#
#   # The bearer token: printable ASCII without spaces (surrounding whitespace is ignored).
#   openssl rand -hex 32 > token
#   kubectl create secret generic dap-planner-token --from-file=token=token
#   rm token   # after giving it to the clients, e.g. as a Secret in their namespace
#
# The server reads both at startup: after replacing either Secret, restart the pods
# (kubectl rollout restart deployment/dap-planner). Applying this file unchanged gives a pod that
# refuses to start (an empty token and an empty certificate are refused), never one without TLS
# or authentication.
apiVersion: v1
kind: Secret
metadata:
  name: dap-planner-tls
  labels: {app.kubernetes.io/name: dap-planner}
type: kubernetes.io/tls
stringData:
  tls.crt: ""   # PEM certificate chain: the ConfigMap's tls.cert, /etc/dap-tls/tls.crt
  tls.key: ""   # PEM private key: tls.key, /etc/dap-tls/tls.key
---
apiVersion: v1
kind: Secret
metadata:
  name: dap-planner-token
  labels: {app.kubernetes.io/name: dap-planner}
type: Opaque
stringData:
  token: ""     # the bearer token: auth.token_file, /etc/dap-auth/token
