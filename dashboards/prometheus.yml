# Example Prometheus config scraping a local `segactl rollout` and `segactl train` (their default
# --metrics-addr; a target that is not running is just down).
#   prometheus --config.file=dashboards/prometheus.yml
# then open http://127.0.0.1:9090 or point Grafana at it (see provisioning/).
global:
  scrape_interval: 5s
  evaluation_interval: 5s

scrape_configs:
  - job_name: segactl
    static_configs:
      - targets: ["127.0.0.1:9464", "127.0.0.1:9465"]
