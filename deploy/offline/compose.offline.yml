# The project's docker-compose.yml on the image made without a registry (build-images.sh):
#
#   sudo deploy/offline/build-images.sh
#   apex-pong cluster up --compose-file deploy/offline/compose.offline.yml --num-actors 4 --workers 2
#
# One image, apex-pong-offline, for every service (one import, no second copy of the root): redis
# and prometheus run Debian's packages from it, the Ray nodes run the project. Every service runs
# as the image's user apex (uid 1000; the volumes' mount points belong to it). Grafana has no
# Debian package: in its place runs apex_pong.telemetry.panel_check, which reads the same
# provisioned datasource and dashboards, asks Prometheus every panel's query as Grafana would and
# serves the answers on the same port (/api/health, /api/panels). Everything else (passwords,
# volumes, health checks, ports) is the main file's.
services:
  redis:
    image: apex-pong-offline:${APEX_OFFLINE_TAG:-latest}
  ray-head:
    image: apex-pong-offline:${APEX_OFFLINE_TAG:-latest}
  ray-worker:
    image: apex-pong-offline:${APEX_OFFLINE_TAG:-latest}
  prometheus:
    image: apex-pong-offline:${APEX_OFFLINE_TAG:-latest}
    entrypoint: ["/usr/bin/prometheus"]
  grafana:
    image: apex-pong-offline:${APEX_OFFLINE_TAG:-latest}
    entrypoint: ["/usr/bin/tini", "--"]
    command: ["python", "-m", "apex_pong.telemetry.panel_check", "--serve", "0.0.0.0:3000", "--every", "10"]
