# The server's TOML configuration, mounted at /etc/dap and passed with --config. Every key and its
# DAP_* environment variable: docs/DEPLOYMENT.md. deploy/k8s-check.sh loads this file with
# `dap-server --print-config`, so a bad key or value fails the tests, and fails them too when TLS
# or the bearer token is off, or read from anywhere but the Secrets the Deployment mounts.
# The addresses are all interfaces of the pod's own network namespace (loopback and the pod IP):
# who may connect is decided by networkpolicy.yaml, and every API call also needs TLS and the token.
apiVersion: v1
kind: ConfigMap
metadata:
  name: dap-planner-config
  labels: {app.kubernetes.io/name: dap-planner}
data:
  dap.toml: |
    addr = "0.0.0.0:50051"
    metrics_addr = "0.0.0.0:9090"
    model_dir = "/srv/dap/models/dap-small"

    [scheduler]
    max_batch_size = 16
    max_inflight_rows = 32
    max_queue_size = 256
    max_queue_rows = 1024
    lanes = 2
    intra_threads = 1

    [limits]
    max_message_bytes = 4194304

    [log]
    format = "json"

    # The Secret dap-planner-tls (type kubernetes.io/tls), mounted read-only at /etc/dap-tls:
    # the gRPC port serves TLS only. For mutual TLS add the clients' CA bundle to a Secret, mount
    # it and set client_ca (docs/DEPLOYMENT.md).
    [tls]
    cert = "/etc/dap-tls/tls.crt"
    key = "/etc/dap-tls/tls.key"

    # The Secret dap-planner-token, mounted read-only at /etc/dap-auth: every RPC except
    # grpc.health.v1 needs `authorization: Bearer <token>`.
    [auth]
    token_file = "/etc/dap-auth/token"
