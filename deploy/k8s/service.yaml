# The Service clients use: the gRPC port only (TLS, bearer token). Metrics have their own
# Service, metrics-service.yaml.
# Headless: gRPC keeps one HTTP/2 connection per client, which a ClusterIP would pin to one pod.
# DNS returns every ready pod's address and clients balance across them (dns:/// resolvers with
# round_robin, or a mesh; `dap-cli score` resolves the name to every address itself and
# re-resolves it periodically, see score-job.yaml). Being headless, it forwards nothing itself: clients reach the pods'
# addresses, and networkpolicy.yaml decides which of them may connect to which port.
apiVersion: v1
kind: Service
metadata:
  name: dap-planner
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: dap-planner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
