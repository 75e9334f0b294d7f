# Prometheus of compose.yaml: both replicas' admin listeners (/metrics).
global:
  scrape_interval: 15s
  evaluation_interval: 15s

scrape_configs:
  - job_name: lavira
    metrics_path: /metrics
    static_configs:
      - targets: ["lavira-1:9090", "lavira-2:9090"]
