# Offline scoring: an Indexed Job shards the scene files under /data/scenes over `completions`
# pods; pod JOB_COMPLETION_INDEX takes every file whose position (sorted) modulo SHARDS equals its
# index and runs `dap-cli score` against the planner Service, writing under /data/out/<index>/.
# Keep SHARDS equal to completions. The volume claim dap-scenes holds scenes and results.
# Its pods carry the client label that networkpolicy.yaml admits to the gRPC port.
# TLS and the bearer token, from the Deployment's own Secrets, mounted read-only (mode 0440, group
# 10001): of dap-planner-tls only the certificate, tls.crt, as /etc/dap-tls/ca.crt (never the
# key), which verifies the server when its certificate is self-signed; for a certificate a CA
# signed, take that CA's certificate instead (cert-manager's `ca.crt` key of the same Secret: set
# the item's key to ca.crt). dap-cli dials dap-planner.<namespace>.svc, the name the certificate
# must carry (docs/DEPLOYMENT.md).
# The Service is headless, so that name resolves to every ready planner pod: `dap-cli score`
# balances each pod's requests over all of them (power of two choices, least in flight), and
# resolves the name again every 10 s (--resolve-interval-s), so a pod that starts during the Job
# takes work and one that goes away is dropped; a scene whose call failed on a pod going away is
# retried on another (docs/SCORING.md). TLS verifies the name, not the pod address, on each pod.
# The per-pod counts are at the end of the log and in report.json `endpoints`.
apiVersion: batch/v1
kind: Job
metadata:
  name: dap-score
  labels: {app.kubernetes.io/name: dap-score}
spec:
  completionMode: Indexed
  completions: 8
  parallelism: 4
  backoffLimitPerIndex: 2
  maxFailedIndexes: 1
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels: {app.kubernetes.io/name: dap-score, dap-planner/client: "true"}
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The Secret volumes' files are root-owned, mode 0440: the group lets dap-cli read them.
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: score
          image: dap-planner:0.1.0
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -eu
              files=$(find /data/scenes -name '*.dapscene' | sort | awk -v n="$SHARDS" -v i="$JOB_COMPLETION_INDEX" '(NR - 1) % n == i')
              [ -n "$files" ] || { echo "shard $JOB_COMPLETION_INDEX: no files"; exit 0; }
              # shellcheck disable=SC2086
              exec /usr/local/bin/dap-cli score --server "$SERVER" --scenes $files \
                --concurrency "$CONCURRENCY" --out "/data/out/$JOB_COMPLETION_INDEX"
          env:
            - {name: SHARDS, value: "8"}
            - {name: CONCURRENCY, value: "8"}
            - name: POD_NAMESPACE
              valueFrom: {fieldRef: {fieldPath: metadata.namespace}}
            # https:// and the CA: TLS, verifying the name dap-planner.<namespace>.svc.
            - {name: SERVER, value: "https://dap-planner.$(POD_NAMESPACE).svc:50051"}
            - {name: DAP_CLI_TLS_CA, value: /etc/dap-tls/ca.crt}
            - {name: DAP_CLI_TOKEN_FILE, value: /etc/dap-auth/token}
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: tls, mountPath: /etc/dap-tls, readOnly: true}
            - {name: token, mountPath: /etc/dap-auth, readOnly: true}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: dap-scenes}
        # The server's certificate only, as the CA that verifies it: DAP_CLI_TLS_CA.
        - name: tls
          secret:
            secretName: dap-planner-tls
            defaultMode: 0440
            items:
              - {key: tls.crt, path: ca.crt}
        # token: DAP_CLI_TOKEN_FILE.
        - name: token
          secret:
            secretName: dap-planner-token
            defaultMode: 0440
            items:
              - {key: token, path: token}
