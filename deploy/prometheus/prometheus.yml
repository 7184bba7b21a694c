# Prometheus for an apex-pong cluster (docker-compose.yml mounts this folder at /etc/prometheus).
# Two jobs: the trainer's own exporter (learner, replay and every actor's figures, relayed by the
# runner process) and Ray's per-node metrics, found through the service-discovery file that Ray's
# head keeps up to date. tests/integration/test_prometheus.py renders a local copy of this file
# (targets swapped for 127.0.0.1 ports); keep the job names and the rule_files entry.
global:
  scrape_interval: 10s      # Grafana's datasource timeInterval matches this ($__rate_interval)
  evaluation_interval: 10s
  external_labels:
    project: apex-pong

rule_files:
  - rules.yml               # relative to this file

scrape_configs:
  - job_name: apex-pong
    # `apex-pong train --metrics-port 8000` inside the ray-head container.
    static_configs:
      - targets: ["ray-head:8000"]

  - job_name: ray
    # Ray writes the list of its nodes' metrics endpoints into the session directory and links
    # it from its temp dir (default /tmp/ray); compose shares ray-head's /tmp/ray with us.
    file_sd_configs:
      - files:
          - /tmp/ray/prom_metrics_service_discovery.json
        refresh_interval: 30s
    # Ray's token authentication covers /metrics: send the cluster's token, which ray-head.sh
    # copies next to the service-discovery file (readable by Prometheus through group_add).
    authorization:
      type: Bearer
      credentials_file: /tmp/ray/metrics_token
