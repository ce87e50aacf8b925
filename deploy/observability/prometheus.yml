# Prometheus configuration for the DAP planner service, for a local run:
#   dap-server --metrics-addr 127.0.0.1:9090 &
#   prometheus --config.file=deploy/observability/prometheus.yml --web.listen-address=127.0.0.1:9091
# (the planner's metrics default to port 9090, Prometheus's own default port, so move one of
# them). In Kubernetes use prometheus-k8s.yml, which finds the pods through the DNS name of
# their metrics Service.
# Rule files are resolved relative to this file.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/recording.yml
  - rules/alerts.yml

scrape_configs:
  - job_name: dap-planner
    # Plans take tens to hundreds of milliseconds: a 5 s scrape sees bursts.
    scrape_interval: 5s
    scrape_timeout: 5s
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9090"]
        labels:
          service: dap-planner
