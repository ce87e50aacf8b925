# First draft: one Deployment and a headless Service (gRPC pins connections, so clients balance
# across pod addresses themselves).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dap-planner
  labels: {app: dap-planner}
spec:
  replicas: 2
  selector:
    matchLabels: {app: dap-planner}
  template:
    metadata:
      labels: {app: dap-planner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      securityContext: {runAsNonRoot: true}
      containers:
        - name: dap-server
          image: dap-planner:latest
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          readinessProbe:
            grpc: {port: 50051, service: dap.v1.Planner}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {memory: 2Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: dap-planner
spec:
  clusterIP: None
  selector: {app: dap-planner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
