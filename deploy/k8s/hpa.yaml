# Scales on CPU: each lane keeps its cores busy while requests are queued.
# A better signal is the queue: with prometheus-adapter exposing dap_queue_depth as a pods
# metric (rule: seriesQuery 'dap_queue_depth{namespace!="",pod!=""}', metricsQuery
# 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'), add:
#   - type: Pods
#     pods:
#       metric: {name: dap_queue_depth}
#       target: {type: AverageValue, averageValue: "8"}
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: dap-planner
  labels: {app.kubernetes.io/name: dap-planner}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: dap-planner}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
