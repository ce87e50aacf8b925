# Grafana data source for the dashboard: point `url` at the Prometheus that loads
# deploy/observability/prometheus.yml (docs/OBSERVABILITY.md).
apiVersion: 1
datasources:
  - name: Prometheus
    type: prometheus
    uid: prometheus
    access: proxy
    url: http://127.0.0.1:9091
    isDefault: true
    jsonData:
      timeInterval: 5s
