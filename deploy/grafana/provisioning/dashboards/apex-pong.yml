# Loads the generated dashboards; docker-compose.yml mounts the repository's dashboards/
# folder at /var/lib/grafana/dashboards/apex-pong.
apiVersion: 1
providers:
  - name: apex-pong
    orgId: 1
    folder: apex-pong
    type: file
    disableDeletion: true
    allowUiUpdates: false
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/apex-pong
      foldersFromFilesStructure: false
