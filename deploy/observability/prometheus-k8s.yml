# Prometheus configuration for the DAP planner in Kubernetes (deploy/k8s/deployment.yaml).
# The metrics have their own headless Service, dap-planner-metrics (deploy/k8s/metrics-service.yaml;
# the clients' Service dap-planner carries the gRPC port only), so its DNS name resolves to every
# pod's address: DNS service discovery finds each replica without cluster API access (and works
# with builds of Prometheus without Kubernetes discovery, such as Debian's). Change the namespace
# in `names`. The pods admit Prometheus only from the pods and namespace that
# deploy/k8s/networkpolicy.yaml names (app.kubernetes.io/name: prometheus in "monitoring").
# deploy/k8s-check.sh checks that `names` and `port` are that Service and the metrics port.
# The job is "dap-planner", the job the rules and the dashboard expect.
global:
  scrape_interval: 15s
  scrape_timeout: 10s
  evaluation_interval: 15s

rule_files:
  - rules/recording.yml
  - rules/alerts.yml

scrape_configs:
  - job_name: dap-planner
    scrape_interval: 5s
    scrape_timeout: 5s
    metrics_path: /metrics
    dns_sd_configs:
      - names: ["dap-planner-metrics.default.svc.cluster.local"]
        type: A
        port: 9090
        refresh_interval: 30s
