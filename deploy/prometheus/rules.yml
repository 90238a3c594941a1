# Alerts on the metrics of edge_agent/metrics.py and model_server/metrics.py, grouped by the target labels of prometheus.yml
# (job, instance, and cart or server). Check: promtool check rules deploy/prometheus/rules.yml.
# tests/test_monitoring.py also runs `promtool test rules` on each alert and loads them into a
# real Prometheus.
groups:
  - name: bilivla-availability
    rules:
      - alert: BiliVLAServerDown
        expr: up{job="bilivla-server"} == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "Model server {{ $labels.server }} ({{ $labels.instance }}) does not answer /metrics"
          description: >-
            Prometheus has not scraped {{ $labels.instance }} for 30 s. Carts whose pool this server
            serves fall back (backward) on every deadline it misses. Check the `bilivla serve` process
            and its log, its http_port, and the network to the GPU box.

      - alert: BiliVLAEdgeDown
        expr: up{job="bilivla-edge"} == 0
        for: 30s
        labels:
          severity: critical
        annotations:
          summary: "Edge agent of cart {{ $labels.cart }} ({{ $labels.instance }}) does not answer /metrics"
          description: >-
            Prometheus has not scraped {{ $labels.instance }} for 30 s: the cart is not monitored.
            Check the `bilivla edge` process, its metrics_port and metrics_host, and the cart's network.

  - name: bilivla-edge
    rules:
      - alert: BiliVLADecisionDeadlineMisses
        expr: |
          sum by (job, instance, cart) (rate(bilivla_edge_fallback_total{reason="deadline_miss"}[2m]))
            / sum by (job, instance, cart) (rate(bilivla_edge_steps_total[2m]))
            > 0.05
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Cart {{ $labels.cart }} misses the decision deadline on {{ $value | humanizePercentage }} of its decisions"
          description: >-
            More than 5 % of the cart's model requests got no valid decision by decision_deadline_s
            over the last 2 minutes, and the supervisor backed off each time. Check the model
            servers' queue and prefill time (dashboard "BiliVLA"), their load and the network.

      - alert: BiliVLAFallbackRate
        expr: |
          sum by (job, instance, cart) (rate(bilivla_edge_fallback_total[5m]))
            / sum by (job, instance, cart) (rate(bilivla_edge_steps_total[5m]))
            > 0.2
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Cart {{ $labels.cart }}: the supervisor overrides {{ $value | humanizePercentage }} of its decisions"
          description: >-
            Fallbacks of any reason (deadline misses, wall contact, stale frames, format failures …)
            exceed 20 % of the cart's decisions over 5 minutes. See "Fallbacks by reason" on the
            dashboard for which.

  - name: bilivla-server
    rules:
      - alert: BiliVLAFormatFailures
        expr: |
          sum by (job, instance, server) (rate(bilivla_server_format_failures_total[5m]))
            / sum by (job, instance, server) (rate(bilivla_server_requests_total[5m]))
            > 0.02
        for: 2m
        labels:
          severity: warning
        annotations:
          summary: "Model server {{ $labels.server }}: {{ $value | humanizePercentage }} of outputs do not parse"
          description: >-
            More than 2 % of the server's requests over 5 minutes ended in model output that did not
            parse under the decision schema. Check which model version it serves (a new adapter?)
            and the server log.

  - name: bilivla-models
    rules:
      # bilivla_server_model_info is an Info metric: its value is always 1 and a new model is a new
      # series (other name/version/digest labels), so changes() of the value never sees it. Count
      # instead the distinct label sets a server exposed in the window: more than one is a change.
      - alert: BiliVLAModelVersionChanged
        expr: count by (job, instance, server) (count_over_time(bilivla_server_model_info[15m])) > 1
        labels:
          severity: info
        annotations:
          summary: "Model server {{ $labels.server }} served {{ $value }} model versions in the last 15 minutes"
          description: >-
            The active model (name, version or digest) of {{ $labels.instance }} changed. Expected
            after `bilivla model activate` or a rollback; otherwise check who changed it.
