# Recording rules of the DAP planner: latency percentiles per stage (p50, p90, p99 from
# histogram_quantile over 5 minutes), request and rejection rates, the error ratio, the mean
# batch size and the queue saturation. Names follow level:metric:operations. Request latency
# is of successful requests (code="OK"): rejections answer in microseconds and would hide it.
groups:
  - name: dap-planner-latency
    rules:
      - record: job_method:dap_request_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, method, le) (rate(dap_request_duration_seconds_bucket{code="OK"}[5m])))
      - record: job_method:dap_request_duration_seconds:p90_5m
        expr: histogram_quantile(0.90, sum by (job, method, le) (rate(dap_request_duration_seconds_bucket{code="OK"}[5m])))
      - record: job_method:dap_request_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, method, le) (rate(dap_request_duration_seconds_bucket{code="OK"}[5m])))
      - record: job:dap_queue_wait_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, le) (rate(dap_queue_wait_seconds_bucket[5m])))
      - record: job:dap_queue_wait_seconds:p90_5m
        expr: histogram_quantile(0.90, sum by (job, le) (rate(dap_queue_wait_seconds_bucket[5m])))
      - record: job:dap_queue_wait_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, le) (rate(dap_queue_wait_seconds_bucket[5m])))
      - record: job_stage:dap_stage_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, stage, le) (rate(dap_stage_duration_seconds_bucket[5m])))
      - record: job_stage:dap_stage_duration_seconds:p90_5m
        expr: histogram_quantile(0.90, sum by (job, stage, le) (rate(dap_stage_duration_seconds_bucket[5m])))
      - record: job_stage:dap_stage_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, stage, le) (rate(dap_stage_duration_seconds_bucket[5m])))
      - record: job_graph:dap_forward_duration_seconds:p50_5m
        expr: histogram_quantile(0.50, sum by (job, graph, le) (rate(dap_forward_duration_seconds_bucket[5m])))
      - record: job_graph:dap_forward_duration_seconds:p90_5m
        expr: histogram_quantile(0.90, sum by (job, graph, le) (rate(dap_forward_duration_seconds_bucket[5m])))
      - record: job_graph:dap_forward_duration_seconds:p99_5m
        expr: histogram_quantile(0.99, sum by (job, graph, le) (rate(dap_forward_duration_seconds_bucket[5m])))
  - name: dap-planner-traffic
    rules:
      - record: job_method_code:dap_requests:rate5m
        expr: sum by (job, method, code) (rate(dap_requests_total[5m]))
      - record: job_method:dap_requests:rate5m
        expr: sum by (job, method) (rate(dap_requests_total[5m]))
      - record: job_reason:dap_rejected:rate5m
        expr: sum by (job, reason) (rate(dap_rejected_total[5m]))
      # Server-side failures over all requests; 0, not "no data", while there are none.
      # INVALID_ARGUMENT, NOT_FOUND and CANCELLED are the caller's doing and not counted.
      - record: job:dap_request_errors:ratio_rate5m
        expr: |
          (
              sum by (job) (rate(dap_requests_total{code=~"INTERNAL|UNAVAILABLE|RESOURCE_EXHAUSTED|DEADLINE_EXCEEDED|UNKNOWN|DATA_LOSS"}[5m]))
            or
              sum by (job) (rate(dap_requests_total[5m])) * 0
          )
          /
          sum by (job) (rate(dap_requests_total[5m]))
      - record: job:dap_batch_size:mean5m
        expr: sum by (job) (rate(dap_batch_size_sum[5m])) / sum by (job) (rate(dap_batch_size_count[5m]))
      - record: job:dap_forward_calls:rate5m
        expr: sum by (job) (rate(dap_forward_calls_total[5m]))
      - record: job:dap_tokens_decoded:rate5m
        expr: sum by (job) (rate(dap_tokens_decoded_total[5m]))
      # The fullest the queue was over the last minute, as a share of its capacity, per server.
      - record: job_instance:dap_queue_saturation:ratio_max1m
        expr: max_over_time(dap_queue_depth[1m]) / dap_queue_capacity
      # The share of answered plans whose trajectory a post-tuning guard held back, per guard
      # (lead, road): every answered plan is one observation of dap_stage_duration_seconds for
      # each stage. A rising road share means the model keeps planning off the road.
      - record: job_guard:dap_post_tune_guarded:ratio_rate5m
        expr: |
          sum by (job, guard) (rate(dap_post_tune_guarded_total[5m]))
          / on (job) group_left
          sum by (job) (rate(dap_stage_duration_seconds_count{stage="post_tune"}[5m]))
