# The metrics port (plaintext /metrics), apart from the clients' Service: headless, so that its
# DNS name lists every ready pod for deploy/observability/prometheus-k8s.yml (DNS discovery, no
# cluster API access). Only Prometheus pods may connect to the port (networkpolicy.yaml).
apiVersion: v1
kind: Service
metadata:
  name: dap-planner-metrics
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: dap-planner}
  ports:
    - {name: metrics, port: 9090, targetPort: metrics, protocol: TCP}
