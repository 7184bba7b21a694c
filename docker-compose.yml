# apex-pong cluster: redis, a Ray head running replay + learner (+ the metrics exporter),
# scalable Ray workers for the actors, Prometheus and Grafana with the dashboards provisioned.
#
#   apex-pong cluster up --num-actors 8 --workers 4    # writes .env (secrets on first use), then
#                                                      # runs `docker compose up` and waits
#   docker compose up --build --scale ray-worker=4     # the same by hand, with a .env of your own
#                                                      # (see .env.example: every setting)
#
# Secrets come from .env (mode 600, never committed): RAY_AUTH_TOKEN (every Ray node and client),
# REDIS_PASSWORD, GRAFANA_ADMIN_PASSWORD; compose refuses to start without them.
# Every published port is bound to ${APEX_PUBLISH_HOST:-127.0.0.1}; the Ray dashboard is not
# published unless asked (deploy/compose/ray-dashboard.yml, `cluster up --ray-dashboard`).
# Inside the compose network the services listen on their container addresses so that they can
# reach one another. The entrypoint scripts are the ones tests run on one machine; see
# deploy/entrypoints/*.sh for their settings, and docs/cluster.md.

x-ray-env: &ray-env
  RAY_AUTH_MODE: token
  RAY_AUTH_TOKEN: ${RAY_AUTH_TOKEN:?set RAY_AUTH_TOKEN in .env (apex-pong cluster up makes one)}
  RAY_NODE_IP: auto
  RAY_PORT: "6379"
  RAY_METRICS_EXPORT_PORT: "8080"
  RAY_TEMP_DIR: /tmp/ray

x-apex-image: &apex-image
  image: ${APEX_IMAGE:-apex-pong:latest}
  init: true
  shm_size: 2gb
  restart: "no"

services:
  redis:
    image: ${REDIS_IMAGE:-redis:7.2-alpine}
    # The password goes in through stdin as a config line, so it is in no process's arguments.
    # Protected mode stays on; the append-only file lives on the redis-data volume.
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf 'requirepass "%s"\n' "$$REDIS_PASSWORD" |
        exec redis-server - --protected-mode yes --bind 0.0.0.0 --port 6379
        --appendonly yes --appendfsync everysec --dir /data --save ""
    environment:
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env (apex-pong cluster up makes one)}
    volumes:
      - redis-data:/data
    healthcheck:
      test: ["CMD-SHELL", "REDISCLI_AUTH=\"$$REDIS_PASSWORD\" redis-cli -h 127.0.0.1 ping | grep -q PONG"]
      interval: 5s
      timeout: 5s
      retries: 20

  ray-head:
    <<: *apex-image
    build:
      context: .
      dockerfile: deploy/Dockerfile
    hostname: ray-head
    command: ["/app/deploy/entrypoints/ray-head.sh"]
    environment:
      <<: *ray-env
      # The dashboard listens inside the container only; deploy/compose/ray-dashboard.yml
      # opens it to the host's 127.0.0.1.
      RAY_DASHBOARD_HOST: ${RAY_DASHBOARD_HOST:-127.0.0.1}
      # One CPU for the learner: the actors go to the workers (replay shards reserve none).
      RAY_NUM_CPUS: ${RAY_HEAD_NUM_CPUS:-1}
      APEX_TRAIN: ${APEX_TRAIN:-1}
      APEX_WAIT_WORKERS: ${APEX_WORKERS:-2}
      APEX_NUM_ACTORS: ${APEX_NUM_ACTORS:-4}
      APEX_ALGO: ${APEX_ALGO:-dqn}
      APEX_ENV_STEPS: ${APEX_ENV_STEPS:-1000000}
      APEX_METRICS_PORT: "8000"
      APEX_METRICS_HOST: 0.0.0.0
      APEX_RUN_DIR: ${APEX_RUN_DIR:-}
      APEX_REDIS_URL: redis://redis:6379/0
      REDIS_PASSWORD: ${REDIS_PASSWORD:?set REDIS_PASSWORD in .env}
      APEX_TRAIN_ARGS: ${APEX_TRAIN_ARGS:---obs state --env-preset baseline}
    volumes:
      - ray-tmp:/tmp/ray
      - runs:/app/runs
    ports:
      - "${APEX_PUBLISH_HOST:-127.0.0.1}:${APEX_METRICS_PUBLISH_PORT:-8000}:8000"   # the trainer's /metrics
    healthcheck:
      test: ["CMD-SHELL", "ray health-check --address \"$$(hostname -i | awk '{print $$1}'):6379\""]
      # `ray health-check` imports Ray: seconds on a busy machine.
      interval: 10s
      timeout: 60s
      retries: 30
      start_period: 30s
    depends_on:
      redis:
        condition: service_healthy

  ray-worker:
    <<: *apex-image
    command: ["/app/deploy/entrypoints/ray-worker.sh"]
    environment:
      <<: *ray-env
      RAY_HEAD_ADDRESS: ray-head:6379
      RAY_NUM_CPUS: ${RAY_WORKER_NUM_CPUS:-2}
    depends_on:
      ray-head:
        condition: service_healthy

  prometheus:
    image: ${PROMETHEUS_IMAGE:-prom/prometheus:v2.53.2}
    command:
      - --config.file=/etc/prometheus/prometheus.yml
      - --storage.tsdb.path=/prometheus
      - --storage.tsdb.retention.time=15d
      - --web.listen-address=0.0.0.0:9090
    volumes:
      - ./deploy/prometheus:/etc/prometheus:ro
      - ray-tmp:/tmp/ray:ro           # Ray's service-discovery file and metrics token, from ray-head
      - prometheus-data:/prometheus
    # The group of the image's user apex (uid/gid 1000), which owns /tmp/ray/metrics_token (640).
    group_add: ["1000"]
    ports:
      - "${APEX_PUBLISH_HOST:-127.0.0.1}:${PROMETHEUS_PORT:-9090}:9090"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:9090/-/ready"]
      interval: 5s
      timeout: 5s
      retries: 30
    depends_on:
      ray-head:
        condition: service_started

  grafana:
    image: ${GRAFANA_IMAGE:-grafana/grafana-oss:11.2.2}
    environment:
      GF_SECURITY_ADMIN_USER: admin
      GF_SECURITY_ADMIN_PASSWORD: ${GRAFANA_ADMIN_PASSWORD:?set GRAFANA_ADMIN_PASSWORD in .env (apex-pong cluster up makes one)}
      GF_AUTH_ANONYMOUS_ENABLED: ${GRAFANA_ANONYMOUS:-false}
      GF_AUTH_ANONYMOUS_ORG_ROLE: Viewer
      GF_USERS_ALLOW_SIGN_UP: "false"
      GF_ANALYTICS_REPORTING_ENABLED: "false"
      GF_DASHBOARDS_DEFAULT_HOME_DASHBOARD_PATH: /var/lib/grafana/dashboards/apex-pong/training.json
    volumes:
      - ./deploy/grafana/provisioning:/etc/grafana/provisioning:ro
      - ./dashboards:/var/lib/grafana/dashboards/apex-pong:ro
      - grafana-data:/var/lib/grafana
    ports:
      - "${APEX_PUBLISH_HOST:-127.0.0.1}:${GRAFANA_PORT:-3000}:3000"
    healthcheck:
      test: ["CMD-SHELL", "wget -q -O /dev/null http://127.0.0.1:3000/api/health"]
      interval: 5s
      timeout: 5s
      retries: 30
    depends_on:
      prometheus:
        condition: service_healthy

volumes:
  ray-tmp:
  runs:
  redis-data:
  prometheus-data:
  grafana-data:
