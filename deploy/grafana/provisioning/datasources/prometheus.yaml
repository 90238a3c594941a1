# Grafana datasource for the BiliVLA dashboards (deploy/grafana/dashboards/*.json refer to its uid).
# Mount deploy/grafana/provisioning at /etc/grafana/provisioning.
apiVersion: 1

datasources:
  - name: Prometheus (BiliVLA)
    uid: bilivla-prometheus
    type: prometheus
    access: proxy
    # The Prometheus of deploy/prometheus/prometheus.yml.
    url: http://localhost:9090
    isDefault: true
    editable: false
    jsonData:
      # Prometheus's scrape_interval, so $__rate_interval spans enough samples.
      timeInterval: 5s
      httpMethod: POST
