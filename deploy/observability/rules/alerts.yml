# Alerting rules of the DAP planner. They read the recording rules of recording.yml, so load
# both files. Budgets are the thresholds below; change them here (and in rules/tests.yml).
groups:
  - name: dap-planner-alerts
    rules:
      # Latency budget: p99 of successful Plans over 500 ms for 5 minutes. The fixture model
      # answers in ~30 ms at batch 1 and ~260 ms p99 at 8 concurrent clients on 2 cores.
      - alert: DapPlanLatencyP99OverBudget
        expr: job_method:dap_request_duration_seconds:p99_5m{method="Plan"} > 0.5
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.job }}: Plan p99 latency {{ $value | humanizeDuration }} is over the 500 ms budget"
          description: >-
            Look at dap_stage_duration_seconds (which stage grew), dap_queue_wait_seconds
            (queueing) and dap_batch_size (batches too large or too small).

      # More than 5% of requests failed on the server's side (overloaded, deadline, internal).
      - alert: DapErrorRatioHigh
        expr: job:dap_request_errors:ratio_rate5m > 0.05
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.job }}: {{ $value | humanizePercentage }} of requests fail"
          description: >-
            dap_requests_total by code and dap_rejected_total by reason say which errors.

      # The queue ran above 80% of its capacity for 2 minutes, or requests are being shed.
      - alert: DapQueueSaturated
        expr: |
          job_instance:dap_queue_saturation:ratio_max1m > 0.8
            or
          sum by (job, instance) (rate(dap_rejected_total{reason="overloaded"}[5m])) > 0
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "{{ $labels.instance }}: queue saturated (RESOURCE_EXHAUSTED answers or a nearly full queue)"
          description: >-
            Add replicas or lanes, or raise scheduler.max_queue_size if latency allows.

      # No planner exports dap_model_info == 1: the target is down (the server exits when it
      # cannot load its model), exports no model, or no target was discovered at all.
      - alert: DapModelNotLoaded
        expr: |
          up{job="dap-planner"} == 0
            or
          (up{job="dap-planner"} == 1 unless on (job, instance) (dap_model_info == 1))
            or
          absent(up{job="dap-planner"})
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "{{ $labels.instance }}: no model loaded (target down or not serving a model)"
          description: >-
            dap-server exits when its model directory does not load: check its logs for the
            file it names.
