# Grafana datasource provisioning: a Prometheus at localhost:9090 (the server run with
# dashboards/prometheus.yml). Copy or mount this directory as /etc/grafana/provisioning.
apiVersion: 1

datasources:
  - name: Prometheus
    type: prometheus
    uid: prometheus
    access: proxy
    url: http://localhost:9090
    isDefault: true
    editable: true
    jsonData:
      timeInterval: 5s
