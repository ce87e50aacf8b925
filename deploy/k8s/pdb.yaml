# Voluntary disruptions (node drains, upgrades) keep at least one planner serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: dap-planner
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: dap-planner}
