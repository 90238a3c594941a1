# Prometheus for BiliVLA: every OR cart's edge agent and every model server.
#   prometheus --config.file deploy/prometheus/prometheus.yml
#   promtool check config deploy/prometheus/prometheus.yml   (checks rules.yml too)
#
# Targets:
#   * bilivla-edge: `bilivla edge` serves /metrics on EdgeConfig.metrics_port (9101) and
#     metrics_host (127.0.0.1 by default: set "0.0.0.0" on a cart that is scraped from elsewhere,
#     as deploy/cart.example.toml does).
#   * bilivla-server: `bilivla serve` serves /metrics of its HTTP API on ServerConfig.http_port
#     (off by default; deploy/server.example.toml uses 9102 on http_host "0.0.0.0").
#
# Per cart: one edge agent runs per cart and its metrics carry no cart label, so `cart` is a target
# label. Give each target its id under `labels:` (the edge's cart_id); a target without one gets its
# host name from the relabelling below. Model servers get a `server` label (ServerConfig.server_id)
# the same way. Dashboards (deploy/grafana/) and rules.yml group by these labels.
global:
  scrape_interval: 5s   # carts decide at 2-5 Hz; Grafana's datasource timeInterval matches this
  scrape_timeout: 4s
  evaluation_interval: 5s

rule_files:
  - rules.yml   # relative to this file

# No Alertmanager is configured here: add one under `alerting:` to route the alerts of rules.yml.

scrape_configs:
  - job_name: bilivla-edge
    metrics_path: /metrics
    static_configs:
      - targets: ["or-cart-1:9101"]
        labels:
          cart: or-cart-1
    relabel_configs:
      # cart defaults to the target's host name when the target has no cart label.
      - source_labels: [cart, __address__]
        regex: ";([^:]+)(:[0-9]+)?"
        target_label: cart
        replacement: "$1"

  - job_name: bilivla-server
    metrics_path: /metrics
    static_configs:
      - targets: ["gpu-1:9102"]
        labels:
          server: gpu-1
    relabel_configs:
      # server defaults to the target's host name when the target has no server label.
      - source_labels: [server, __address__]
        regex: ";([^:]+)(:[0-9]+)?"
        target_label: server
        replacement: "$1"
