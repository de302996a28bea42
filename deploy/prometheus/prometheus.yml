# Example Prometheus scrape configuration for Capstan (docker-compose service names as hosts).
#
# - The APIs serve /metrics on their HTTP port. It needs no API key unless
#   CAPSTAN_METRICS_REQUIRE_ADMIN=true; then give each API job an `authorization` block with an
#   admin key (see the commented example) kept in a file readable by Prometheus only.
# - Each worker serves its own /metrics on CAPSTAN_WORKER_METRICS_PORT (9102 in
#   docker-compose.yml); list every worker host, or replace static_configs with your service
#   discovery (dns_sd_configs, kubernetes_sd_configs) when workers scale out.
# - Queue depth, live workers and Redis memory come from the APIs (each reports the queue it
#   feeds); with several API replicas, aggregate with max by (queue).
global:
  scrape_interval: 15s
  scrape_timeout: 10s

scrape_configs:
  - job_name: capstan-planning-api
    metrics_path: /metrics
    static_configs:
      - targets: ["api:8000"]
    # authorization:
    #   type: Bearer
    #   credentials_file: /etc/prometheus/capstan-admin-key

  - job_name: capstan-fitting-api
    metrics_path: /metrics
    static_configs:
      - targets: ["fitting:8001"]

  - job_name: capstan-workers
    metrics_path: /metrics
    static_configs:
      - targets: ["worker-planning:9102", "worker-fitting:9102"]
