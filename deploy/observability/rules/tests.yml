# promtool test rules rules/tests.yml: the alerts fire on synthetic series, and stay quiet on
# a healthy server.
rule_files:
  - recording.yml
  - alerts.yml

evaluation_interval: 1m

tests:
  # Successful Plans of ~0.8 s on instance a (over budget), ~0.1 s on instance b (within).
  - interval: 1m
    input_series:
      - series: 'dap_request_duration_seconds_bucket{job="dap-planner",instance="a",method="Plan",code="OK",le="0.25"}'
        values: '0+0x20'
      - series: 'dap_request_duration_seconds_bucket{job="dap-planner",instance="a",method="Plan",code="OK",le="0.5"}'
        values: '0+0x20'
      - series: 'dap_request_duration_seconds_bucket{job="dap-planner",instance="a",method="Plan",code="OK",le="1"}'
        values: '0+60x20'
      - series: 'dap_request_duration_seconds_bucket{job="dap-planner",instance="a",method="Plan",code="OK",le="+Inf"}'
        values: '0+60x20'
      - series: 'dap_request_duration_seconds_bucket{job="fast",instance="b",method="Plan",code="OK",le="0.25"}'
        values: '0+60x20'
      - series: 'dap_request_duration_seconds_bucket{job="fast",instance="b",method="Plan",code="OK",le="+Inf"}'
        values: '0+60x20'
    promql_expr_test:
      - expr: job_method:dap_request_duration_seconds:p50_5m{job="dap-planner"}
        eval_time: 10m
        exp_samples:
          - labels: 'job_method:dap_request_duration_seconds:p50_5m{job="dap-planner",method="Plan"}'
            value: 0.75
    alert_rule_test:
      - alertname: DapPlanLatencyP99OverBudget
        eval_time: 4m
        exp_alerts: []
      - alertname: DapPlanLatencyP99OverBudget
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: warning, job: dap-planner, method: Plan}
            exp_annotations:
              summary: "dap-planner: Plan p99 latency 995ms is over the 500 ms budget"
              description: "Look at dap_stage_duration_seconds (which stage grew), dap_queue_wait_seconds (queueing) and dap_batch_size (batches too large or too small)."

  # 10 of every 110 requests fail with INTERNAL; INVALID_ARGUMENT (the caller's) is not counted.
  - interval: 1m
    input_series:
      - series: 'dap_requests_total{job="dap-planner",instance="a",method="Plan",code="OK"}'
        values: '0+100x20'
      - series: 'dap_requests_total{job="dap-planner",instance="a",method="Plan",code="INTERNAL"}'
        values: '0+10x20'
      - series: 'dap_requests_total{job="clients-err",instance="b",method="Plan",code="OK"}'
        values: '0+100x20'
      - series: 'dap_requests_total{job="clients-err",instance="b",method="Plan",code="INVALID_ARGUMENT"}'
        values: '0+50x20'
    promql_expr_test:
      - expr: job:dap_request_errors:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job:dap_request_errors:ratio_rate5m{job="clients-err"}'
            value: 0
          - labels: 'job:dap_request_errors:ratio_rate5m{job="dap-planner"}'
            value: 0.09090909090909091
    alert_rule_test:
      - alertname: DapErrorRatioHigh
        eval_time: 10m
        exp_alerts:
          - exp_labels: {severity: critical, job: dap-planner}
            exp_annotations:
              summary: "dap-planner: 9.091% of requests fail"
              description: "dap_requests_total by code and dap_rejected_total by reason say which errors."

  # Instance a keeps 9 of 10 queue slots busy; b sheds load; c is healthy.
  - interval: 1m
    input_series:
      - series: 'dap_queue_depth{job="dap-planner",instance="a"}'
        values: '9x10'
      - series: 'dap_queue_capacity{job="dap-planner",instance="a"}'
        values: '10x10'
      - series: 'dap_rejected_total{job="dap-planner",instance="a",reason="overloaded"}'
        values: '0x10'
      - series: 'dap_queue_depth{job="dap-planner",instance="b"}'
        values: '1x10'
      - series: 'dap_queue_capacity{job="dap-planner",instance="b"}'
        values: '10x10'
      - series: 'dap_rejected_total{job="dap-planner",instance="b",reason="overloaded"}'
        values: '0+5x10'
      - series: 'dap_queue_depth{job="dap-planner",instance="c"}'
        values: '2x10'
      - series: 'dap_queue_capacity{job="dap-planner",instance="c"}'
        values: '10x10'
      - series: 'dap_rejected_total{job="dap-planner",instance="c",reason="overloaded"}'
        values: '0x10'
    alert_rule_test:
      - alertname: DapQueueSaturated
        eval_time: 1m
        exp_alerts: []
      - alertname: DapQueueSaturated
        eval_time: 5m
        exp_alerts:
          - exp_labels: {severity: warning, job: dap-planner, instance: a}
            exp_annotations:
              summary: "a: queue saturated (RESOURCE_EXHAUSTED answers or a nearly full queue)"
              description: "Add replicas or lanes, or raise scheduler.max_queue_size if latency allows."
          - exp_labels: {severity: warning, job: dap-planner, instance: b}
            exp_annotations:
              summary: "b: queue saturated (RESOURCE_EXHAUSTED answers or a nearly full queue)"
              description: "Add replicas or lanes, or raise scheduler.max_queue_size if latency allows."

  # a serves its model; b is up without one; c is down.
  - interval: 1m
    input_series:
      - series: 'up{job="dap-planner",instance="a"}'
        values: '1x10'
      - series: 'dap_model_info{job="dap-planner",instance="a",name="dap-fixture",version="1"}'
        values: '1x10'
      - series: 'up{job="dap-planner",instance="b"}'
        values: '1x10'
      - series: 'up{job="dap-planner",instance="c"}'
        values: '0x10'
    alert_rule_test:
      - alertname: DapModelNotLoaded
        eval_time: 5m
        exp_alerts:
          - exp_labels: {severity: critical, job: dap-planner, instance: b}
            exp_annotations:
              summary: "b: no model loaded (target down or not serving a model)"
              description: "dap-server exits when its model directory does not load: check its logs for the file it names."
          - exp_labels: {severity: critical, job: dap-planner, instance: c}
            exp_annotations:
              summary: "c: no model loaded (target down or not serving a model)"
              description: "dap-server exits when its model directory does not load: check its logs for the file it names."

  # No planner target at all.
  - interval: 1m
    input_series:
      - series: 'up{job="other",instance="x"}'
        values: '1x10'
    alert_rule_test:
      - alertname: DapModelNotLoaded
        eval_time: 5m
        exp_alerts:
          - exp_labels: {severity: critical, job: dap-planner}
            exp_annotations:
              summary: ": no model loaded (target down or not serving a model)"
              description: "dap-server exits when its model directory does not load: check its logs for the file it names."

  # 100 plans a minute; the lead guard held back 20 of them, the road guard 5.
  - interval: 1m
    input_series:
      - series: 'dap_stage_duration_seconds_count{job="dap-planner",instance="a",stage="post_tune"}'
        values: '0+100x20'
      - series: 'dap_post_tune_guarded_total{job="dap-planner",instance="a",guard="lead"}'
        values: '0+20x20'
      - series: 'dap_post_tune_guarded_total{job="dap-planner",instance="a",guard="road"}'
        values: '0+5x20'
    promql_expr_test:
      - expr: job_guard:dap_post_tune_guarded:ratio_rate5m
        eval_time: 10m
        exp_samples:
          - labels: 'job_guard:dap_post_tune_guarded:ratio_rate5m{job="dap-planner",guard="lead"}'
            value: 0.2
          - labels: 'job_guard:dap_post_tune_guarded:ratio_rate5m{job="dap-planner",guard="road"}'
            value: 0.05
