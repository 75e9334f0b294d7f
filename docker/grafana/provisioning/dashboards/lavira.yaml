# Loads the dashboards under /var/lib/grafana/dashboards (docker/grafana/dashboards).
apiVersion: 1
providers:
  - name: lavira
    folder: LaViRA
    type: file
    allowUiUpdates: false
    options:
      path: /var/lib/grafana/dashboards
