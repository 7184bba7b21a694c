# apex-pong cluster: redis, a Ray head running replay + learner (+ the metrics exporter),
# scalable Ray workers for the actors, Prometheus and Grafana with the dashboards provisioned.
#
#   export RAY_AUTH_TOKEN=$(openssl rand -hex 32)   # one token for every Ray node and client
#   docker compose up --build --scale ray-worker=4
#   Grafana http://127.0.0.1:3000 (dashboards in folder "apex-pong"), Prometheus :9090, Ray :8265
#
# Every published port is bound to the host's 127.0.0.1; inside the compose network the
# services listen on their container addresses so that they can reach one another.
# The entrypoint scripts are the ones tests run on localhost; see deploy/entrypoints/*.sh for
# their settings, and docs/monitoring.md.

x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN, e.g. export RAY_AUTH_TOKEN=$(openssl rand -hex 32)}
  RAY_NODE_IP: auto
  RAY_PORT: "6379"
  RAY_METRICS_EXPORT_PORT: "8080"
  RAY_TEMP_DIR: /tmp/ray

x-apex-image: &apex-image
  image: apex-pong:latest
  init: true
  shm_size: 2gb
  restart: "no"

services:
  redis:
    image: redis:7.2-alpine
    command: ["redis-server", "--save", "", "--appendonly", "no", "--protected-mode", "no"]

  ray-head:
    <<: *apex-image
    build:
      context: .
      dockerfile: deploy/Dockerfile
    hostname: ray-head
    command: ["/app/deploy/entrypoints/ray-head.sh"]
    environment:
      <<: *ray-env
      RAY_DASHBOARD_HOST: 0.0.0.0
      RAY_NUM_CPUS: ${RAY_HEAD_NUM_CPUS:-2}
      APEX_TRAIN: ${APEX_TRAIN:-1}
      APEX_NUM_ACTORS: ${APEX_NUM_ACTORS:-4}
      APEX_ALGO: ${APEX_ALGO:-dqn}
      APEX_ENV_STEPS: ${APEX_ENV_STEPS:-1000000}
      APEX_METRICS_PORT: "8000"
      APEX_METRICS_HOST: 0.0.0.0
      APEX_REDIS_URL: ${APEX_REDIS_URL:-redis://redis:6379/0}
      APEX_TRAIN_ARGS: ${APEX_TRAIN_ARGS:---obs state --env-preset baseline}
    volumes:
      - ray-tmp:/tmp/ray
      - runs:/app/runs
    ports:
      - "127.0.0.1:8000:8000"   # the trainer's /metrics
      - "127.0.0.1:8265:8265"   # Ray dashboard
    depends_on:
      - redis

  ray-worker:
    <<: *apex-image
    command: ["/app/deploy/entrypoints/ray-worker.sh"]
    environment:
      <<: *ray-env
      RAY_HEAD_ADDRESS: ray-head:6379
      RAY_NUM_CPUS: ${RAY_WORKER_NUM_CPUS:-2}
    depends_on:
      - ray-head

  prometheus:
    image: prom/prometheus:v2.53.2
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.listen-address=0.0.0.0:9090
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - ray-tmp:/tmp/ray:ro           # Ray's service-discovery file, written by ray-head
      - prometheus-data:/prometheus
    ports:
      - "127.0.0.1:9090:9090"
    depends_on:
      - ray-head

  grafana:
    image: grafana/grafana-oss:11.2.2
    environment:
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:-admin}
      GF_AUTH_ANONYMOUS_ENABLED: "true"
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/apex-pong/training.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./dashboards:/var/lib/grafana/dashboards/apex-pong:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "127.0.0.1:3000:3000"
    depends_on:
      - prometheus

volumes:
  ray-tmp:
  runs:
  prometheus-data:
  grafana-data:
