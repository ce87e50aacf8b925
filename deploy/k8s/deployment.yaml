# The planner Deployment. Drain: on scale-down or rollout the pod is removed from the Service's
# endpoints while preStop sleeps (clients re-resolve and stop sending), then SIGTERM: the server
# reports NOT_SERVING, stops accepting RPCs, finishes every accepted one and exits 0.
# terminationGracePeriodSeconds covers preStop (10 s) plus the longest request drain.
# TLS and the bearer token come from two Secrets (examples/secrets.yaml says how to create them);
# until both exist the pod does not start, and the ConfigMap turns neither off.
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
        # For Prometheus set-ups that discover pods by annotation (kubernetes_sd, pod role).
        # deploy/observability/prometheus-k8s.yml finds them through the headless Service
        # dap-planner-metrics instead. Either way only Prometheus pods may connect
        # (networkpolicy.yaml).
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
        # The Secret volumes' files are root-owned, mode 0440: the group lets the server read them.
        fsGroup: 10001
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
          # Kubernetes' native gRPC probes cannot speak TLS (an exec probe running `dap-cli health`
          # with --tls-ca could, at a process per probe), so: startup and readiness open a TCP
          # connection to the gRPC port, which the server binds only once the model, the
          # certificate and the token are loaded, and closes on SIGTERM (the pod leaves the
          # endpoints while it drains); liveness asks the plaintext metrics port, which answers
          # until exit, so a draining pod is not restarted.
          startupProbe:
            tcpSocket: {port: grpc}
            periodSeconds: 2
            failureThreshold: 30
          readinessProbe:
            tcpSocket: {port: grpc}
            periodSeconds: 5
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /metrics, port: metrics}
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
            - {name: tls, mountPath: /etc/dap-tls, readOnly: true}
            - {name: token, mountPath: /etc/dap-auth, readOnly: true}
      volumes:
        - name: config
          configMap: {name: dap-planner-config}
        # tls.crt and tls.key: the ConfigMap's tls.cert and tls.key.
        - name: tls
          secret: {secretName: dap-planner-tls, defaultMode: 0440}
        # token: the ConfigMap's auth.token_file.
        - name: token
          secret: {secretName: dap-planner-token, defaultMode: 0440}
