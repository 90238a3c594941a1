# Alerts on the metrics of edge_agent/metrics.py, edge_agent/recorder.py, model_server/metrics.py and
# apps/console_auth.py, grouped by the target labels of prometheus.yml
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

  - name: bilivla-safety
    rules:
      # bilivla_edge_mode is the supervisor mode as a number (edge_agent/metrics.py MODE_VALUES): 4 = fault.
      - alert: BiliVLAFaultLatched
        expr: max by (job, instance, cart) (bilivla_edge_mode) == 4
        for: 15s
        labels:
          severity: critical
        annotations:
          summary: "Cart {{ $labels.cart }} has latched a fault and holds: it waits for the operator"
          description: >-
            The supervisor of {{ $labels.cart }} is in FAULT: it stopped after repeated fallbacks, a
            drive fault, a stale camera or an operator-visible error, and nothing moves until the
            operator resets it. The console shows the fault text; the edge log and the cart's recording
            say what led to it.

      - alert: BiliVLADriveFault
        expr: sum by (job, instance, cart) (increase(bilivla_edge_fallback_total{reason="drive_fault"}[5m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "Cart {{ $labels.cart }}: a motor drive reported a fault or stopped answering"
          description: >-
            The supervisor quick-stopped or held the drives on a drive fault in the last 5 minutes.
            Check the drive unit's lights and CAN cabling, `docker compose logs edge` (the drive by name
            and node id) and bilivla_edge_can_errors_total before anyone resets the fault.

      - alert: BiliVLACanErrors
        expr: sum by (job, instance, cart) (increase(bilivla_edge_can_errors_total[5m])) > 0
        labels:
          severity: warning
        annotations:
          summary: "Cart {{ $labels.cart }}: {{ $value }} CAN errors (EMCY or failed sends) in 5 minutes"
          description: >-
            The CANopen master saw emergency messages or could not send. Check `ip -details -statistics
            link show can0` (bus-off, error counters), the termination and the drives' power.

      - alert: BiliVLAWallContacts
        expr: |
          sum by (job, instance, cart) (
            increase(bilivla_edge_fallback_total{reason=~"wall_contact_local|wall_contact_model"}[10m])
          ) >= 5
        labels:
          severity: warning
        annotations:
          summary: "Cart {{ $labels.cart }} backed off from the wall {{ $value }} times in 10 minutes"
          description: >-
            The scope touched the wall repeatedly (the model said so, or the cart's own detector saw it)
            and backed off each time. Clinical first: tell the operator, who may pause and reposition by
            hand. If the view is not against the wall, the detector or the model needs a look.

      - alert: BiliVLAWallContactLimit
        expr: sum by (job, instance, cart) (increase(bilivla_edge_fallback_total{reason="wall_contact_limit"}[5m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "Cart {{ $labels.cart }} stopped: too many wall contacts in one stage"
          description: >-
            The supervisor answered more wall contacts in one stage than supervisor.max_wall_contacts_per_stage
            allows and latched a fault (reason wall_contact_limit): the endoscope keeps hitting the wall.
            The cart holds until an operator resets it. Check the endoscope's position, the stage, and the
            model version the cart runs (a weak or wrong adapter?).

      - alert: BiliVLADriveFaultByNode
        expr: sum by (job, instance, cart, node, kind) (increase(bilivla_edge_drive_faults_total[5m])) > 0
        labels:
          severity: critical
        annotations:
          summary: "Cart {{ $labels.cart }}: drive {{ $labels.node }} latched a {{ $labels.kind }} fault"
          description: >-
            The CANopen master latched a drive fault (kind {{ $labels.kind }}: emcy, state, heartbeat,
            no_status, nmt, or master for the edge's own heartbeat) and the cart is quick-stopped until an
            operator resets it. The edge log and the fault text on the console name the drive and what to
            check; "master" means the edge itself was frozen or starved (check its CPU load).

      - alert: BiliVLARecorderAlarm
        expr: max by (job, instance, cart) (bilivla_edge_recorder_alarm) == 1
        for: 1m
        labels:
          severity: warning
        annotations:
          summary: "Cart {{ $labels.cart }} is not recording (full disk or a write error)"
          description: >-
            The flight recorder stopped writing: free space below min_free_bytes, ENOSPC or another
            write error (the edge log says which). The cart goes on, unrecorded; records are dropped and
            counted (bilivla_edge_recorder_dropped_total). Free space on the recordings disk; recording
            resumes by itself and the cut file is recovered.

  - name: bilivla-access
    rules:
      - alert: BiliVLAServerAuthFailures
        expr: sum by (job, instance, server) (increase(bilivla_server_auth_failures_total[10m])) >= 3
        labels:
          severity: warning
        annotations:
          summary: "Model server {{ $labels.server }} refused {{ $value }} requests for their token in 10 minutes"
          description: >-
            Requests to the inference or admin routes came without a token or with a wrong one. A client
            with a stale token, or someone trying: the server log names each client address.

      - alert: BiliVLAConsoleAuthFailures
        expr: sum by (job, instance, cart) (increase(bilivla_console_auth_failures_total{reason="wrong_token"}[10m])) >= 3
        labels:
          severity: warning
        annotations:
          summary: "The console of {{ $labels.cart }} refused {{ $value }} logins in 10 minutes"
          description: >-
            Wrong operator tokens at the console's login. The console log names each client address;
            change the token (every session ends) if someone is guessing.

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
