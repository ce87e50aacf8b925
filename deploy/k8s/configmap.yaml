# The server's TOML configuration, mounted at /etc/dap and passed with --config. Every key and its
# DAP_* environment variable: docs/DEPLOYMENT.md. deploy/k8s-check.sh loads this file with
# `dap-server --print-config`, so a bad key or value fails the tests.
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
    lanes = 1
    intra_threads = 2

    [limits]
    max_message_bytes = 4194304

    [log]
    format = "json"
