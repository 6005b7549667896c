# Prometheus alerting rules for the focusloop daemon (docs/operations.md,
# "Alerts"). Load it with `rule_files: [focusloop-alerts.yml]` in
# prometheus.yml; check with: promtool check rules focusloop-alerts.yml
# The daemon's job is `focusloop`, as in deploy/prometheus.yml.
groups:
  - name: focusloop
    rules:
      - alert: FocusloopDown
        # the daemon is down or its /metrics cannot be scraped
        expr: up{job="focusloop"} == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "focusloop on {{ $labels.instance }} is down or not scraped"
      - alert: FocusloopNoFrames
        # no frames: the loop holds after loop.stale_after_s. Also fires while
        # the bench is idle; silence it outside observing.
        expr: rate(focusloop_frames_received_total[1m]) == 0
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "focusloop on {{ $labels.instance }} receives no TRICK frames"
      - alert: FocusloopFramesLost
        # sequence gaps, or a queue deeper than endpoints.rcvhwm
        expr: increase(focusloop_frames_lost_total[5m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "focusloop on {{ $labels.instance }} lost {{ $value }} frames in 5 min"
      - alert: FocusloopSlow
        # p99 receipt-to-estimate latency above the 5 ms target (docs/performance.md)
        expr: histogram_quantile(0.99, sum by (le) (rate(focusloop_end_to_end_latency_seconds_bucket[5m]))) > 0.005
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "focusloop p99 latency is {{ $value }} s (target 0.005 s)"
      - alert: FocusloopOffsetLimit
        # the offset reached loop.offset_limit_nm (docs/operations.md, the end)
        expr: increase(focusloop_guard_actions_total{guard="offset_limit"}[5m]) > 0
        labels:
          severity: critical
        annotations:
          summary: "focusloop's sodium-focus offset is at loop.offset_limit_nm"
      - alert: FocusloopBackgroundRefused
        # a background collection's master was refused (saturated or non-finite);
        # the previous master stays: take the background again
        expr: increase(focusloop_backgrounds_refused_total[10m]) > 0
        labels:
          severity: warning
        annotations:
          summary: "focusloop on {{ $labels.instance }} refused a new master background"
