# Publish the Ray dashboard on the host's ${APEX_PUBLISH_HOST:-127.0.0.1}:${RAY_DASHBOARD_PORT:-8265}
# (`apex-pong cluster up --ray-dashboard` adds this file). Without it the dashboard listens only
# inside the ray-head container.
services:
  ray-head:
    environment:
      RAY_DASHBOARD_HOST: 0.0.0.0
    ports:
      - "${APEX_PUBLISH_HOST:-127.0.0.1}:${RAY_DASHBOARD_PORT:-8265}:8265"
