# Loads the dashboards of deploy/observability/grafana/dashboards. Set `path` to where they are
# mounted (GF_PATHS_PROVISIONING points Grafana at this provisioning directory).
apiVersion: 1
providers:
  - name: dap
    folder: DAP
    type: file
    allowUiUpdates: false
    options:
      path: /etc/grafana/dashboards/dap
