# Grafana dashboard provisioning: loads dashboards/segactl.json. Mount the repository's
# dashboards/ directory at the path below (or change the path to where it lives).
apiVersion: 1

providers:
  - name: segactl
    orgId: 1
    folder: segactl
    type: file
    disableDeletion: false
    allowUiUpdates: true
    updateIntervalSeconds: 30
    options:
      path: /var/lib/grafana/dashboards/segactl
      foldersFromFilesStructure: false
