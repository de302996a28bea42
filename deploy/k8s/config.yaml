# Every setting is an environment variable (services/settings.py); the production values of
# docker-compose.yml. The Redis password is not here: each pod reads it from the Secret
# capstan-redis and builds REDIS_URL from it.
apiVersion: v1
kind: ConfigMap
metadata:
  name: capstan-config
data:
  CAPSTAN_DATA_DIR: /data
  CAPSTAN_LOG_LEVEL: info
  CAPSTAN_MAX_TIME_LIMIT_S: "600"
  CAPSTAN_VISIBILITY_TIMEOUT_S: "3600"
  CAPSTAN_MAX_BODY_BYTES: "67108864"
  CAPSTAN_MAX_QUEUED_JOBS_PER_TENANT: "200"
  CAPSTAN_RATE_LIMIT_PER_MINUTE: "1200"
  CAPSTAN_AUTH_FAILURES_PER_MINUTE: "300"
  CAPSTAN_METRICS_REQUIRE_ADMIN: "false"
  # off | otlp | console; with otlp, spans go to this collector (OTLP over HTTP)
  CAPSTAN_TRACING: "off"
  CAPSTAN_OTLP_TRACES_ENDPOINT: http://otel-collector.observability:4318/v1/traces
  # matplotlib writes its cache under the (read-only) home directory otherwise
  MPLCONFIGDIR: /tmp/matplotlib
