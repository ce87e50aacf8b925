# Who may connect to the planner pods, and to where they may connect.
# Ingress (any other connection is dropped; the kubelet's probes come from the node and are not
# subject to it):
#   - the gRPC port, from pods labelled dap-planner/client: "true" in this namespace, or in a
#     namespace that carries the same label (both labels are needed there):
#       kubectl label namespace <ns> dap-planner/client=true
#     and in the client pod's template: labels: {dap-planner/client: "true"};
#   - the metrics port, from the Prometheus pods only: app.kubernetes.io/name: prometheus in the
#     namespace "monitoring" (change both to match your Prometheus).
# Egress: none. The server opens no connections and resolves no names (the model comes from the
# image or a volume), so not even DNS is allowed.
# deploy/k8s-check.sh fails when this policy is missing, admits any source or any port, or lets
# clients reach the metrics port.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dap-planner
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: dap-planner}
  policyTypes: [Ingress, Egress]
  ingress:
    - ports:
        - {port: 50051, protocol: TCP}
      from:
        - podSelector:
            matchLabels: {dap-planner/client: "true"}
        - namespaceSelector:
            matchLabels: {dap-planner/client: "true"}
          podSelector:
            matchLabels: {dap-planner/client: "true"}
    - ports:
        - {port: 9090, protocol: TCP}
      from:
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: monitoring}
          podSelector:
            matchLabels: {app.kubernetes.io/name: prometheus}
  egress: []
