# Prometheus scrape configuration for the focusloop daemon.
# Merge into /etc/prometheus/prometheus.yml (or use as is for a local
# Prometheus on the bench host). The daemon serves /metrics on
# 127.0.0.1:9108 ([metrics] host/port in /etc/focusloop/focusloop.toml);
# the systemd unit only allows loopback (IPAddressAllow=localhost), so
# Prometheus runs on the bench host or scrapes through a local agent.
global:
  scrape_interval: 5s      # the loop updates every few seconds; 5 s resolves them
  evaluation_interval: 15s

scrape_configs:
  - job_name: focusloop
    metrics_path: /metrics
    scrape_timeout: 4s
    static_configs:
      - targets: ["127.0.0.1:9108"]
        labels:
          bench: k1ao
