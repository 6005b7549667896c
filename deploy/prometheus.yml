# Prometheus scrape configuration for the focusloop daemon.
# Merge the focusloop job into /etc/prometheus/prometheus.yml (or use the file
# as is for a local Prometheus on the bench host). The daemon serves /metrics
# on 127.0.0.1:9108 ([metrics] host/port in /etc/focusloop/focusloop.toml);
# the systemd unit only allows loopback (IPAddressAllow=localhost), so
# Prometheus runs on the bench host or scrapes through a local agent.
# Check with: promtool check config prometheus.yml
global:
  evaluation_interval: 15s

scrape_configs:
  - job_name: focusloop
    # set on the job, not in global:, so that it holds when only the job is
    # merged: the loop updates every few seconds and 5 s resolves them
    scrape_interval: 5s
    scrape_timeout: 4s
    metrics_path: /metrics
    static_configs:
      - targets: ["127.0.0.1:9108"]
        labels:
          bench: k1ao
