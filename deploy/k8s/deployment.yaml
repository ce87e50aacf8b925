# The planner Deployment. Drain: on scale-down or rollout the pod is removed from the Service's
# endpoints while preStop sleeps (clients re-resolve and stop sending), then SIGTERM: the server
# reports NOT_SERVING, stops accepting RPCs, finishes every accepted one and exits 0.
# terminationGracePeriodSeconds covers preStop (10 s) plus the longest request drain.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dap-planner
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  selector:
    matchLabels: {app.kubernetes.io/name: dap-planner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dap-planner}
      annotations:
        # Prometheus' kubernetes_sd pod role (deploy/observability/prometheus-k8s.yml) keeps pods
        # with these annotations.
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: dap-server
          image: dap-planner:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["--config", "/etc/dap/dap.toml"]
          env:
            - {name: RUST_LOG, value: "info,ort=warn"}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9090, protocol: TCP}
          # Native gRPC probes (grpc.health.v1). Readiness asks for dap.v1.Planner, which goes
          # NOT_SERVING when draining; liveness asks for the overall status "", which stays
          # SERVING until exit, so a draining pod is not restarted.
          startupProbe:
            grpc: {port: 50051, service: dap.v1.Planner}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            grpc: {port: 50051, service: dap.v1.Planner}
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec: {command: ["/bin/sleep", "10"]}
          resources:
            # Requests match scheduler.lanes × intra_threads in the ConfigMap.
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: config, mountPath: /etc/dap, readOnly: true}
      volumes:
        - name: config
          configMap: {name: dap-planner-config}
      # TLS and a bearer token (docs/DEPLOYMENT.md): mount a Secret, e.g.
      #   - name: secrets
      #     secret: {secretName: dap-planner-tls}   # tls.crt, tls.key, ca.crt, token
      # at /etc/dap-secrets, and set in dap.toml
      #   [tls]  cert = "/etc/dap-secrets/tls.crt"  key = "/etc/dap-secrets/tls.key"
      #          client_ca = "/etc/dap-secrets/ca.crt"   (mutual TLS)
      #   [auth] token_file = "/etc/dap-secrets/token"
      # With TLS the native gRPC probes above cannot connect: use exec probes instead.
