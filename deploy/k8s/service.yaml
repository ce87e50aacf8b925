# Headless: gRPC keeps one HTTP/2 connection per client, which a ClusterIP would pin to one pod.
# DNS returns every ready pod's address and clients balance across them (dns:/// resolvers with
# round_robin, or a mesh).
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
    - {name: metrics, port: 9090, targetPort: metrics, protocol: TCP}
