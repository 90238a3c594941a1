# Grafana dashboard provider for the BiliVLA dashboards.
# Mount deploy/grafana/provisioning at /etc/grafana/provisioning and deploy/grafana/dashboards at
# /var/lib/grafana/dashboards/bilivla (the path below).
apiVersion: 1

providers:
  - name: bilivla
    orgId: 1
    folder: BiliVLA
    type: file
    # The JSON files are the source: edit them in the repository, not in the UI.
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/bilivla
