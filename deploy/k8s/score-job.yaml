# Offline scoring: an Indexed Job shards the scene files under /data/scenes over `completions`
# pods; pod JOB_COMPLETION_INDEX takes every file whose position (sorted) modulo SHARDS equals its
# index and runs `dap-cli score` against the planner Service, writing under /data/out/<index>/.
# Keep SHARDS equal to completions. The volume claim dap-scenes holds scenes and results.
# Its pods carry the client label that networkpolicy.yaml admits to the gRPC port. dap-cli has no
# TLS and no bearer-token option yet, so this Job cannot score against the Deployment as shipped
# (TLS and token on) until dap-cli gains both (docs/DEPLOYMENT.md).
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
            - {name: SERVER, value: "http://dap-planner:50051"}
          resources:
            requests: {cpu: 500m, memory: 256Mi}
            limits: {memory: 512Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: dap-scenes}
