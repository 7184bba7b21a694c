# Grafana datasource for the apex-pong dashboards. The uid is fixed: every panel in
# dashboards/*.json names it (apex_pong/telemetry/dashboards.py, DATASOURCE_UID).
apiVersion: 1
datasources:
  - name: Prometheus (apex-pong)
    uid: apex-prometheus
    type: prometheus
    access: proxy
    url: http://prometheus:9090
    isDefault: true
    editable: false
    jsonData:
      # Same as the scrape interval in deploy/prometheus/prometheus.yml, so that
      # $__rate_interval always spans at least four scrapes.
      timeInterval: 10s
