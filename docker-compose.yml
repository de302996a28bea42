# Capstan on one host. Scale out by running more workers anywhere that reaches the same Redis:
#   REDIS_URL=redis://REDIS_HOST:6379/0 celery -A worker.celery_app worker -Q planning -c 2
# Every setting is an environment variable (services/settings.py): REDIS_URL plus CAPSTAN_*.

# Set CAPSTAN_REDIS_PASSWORD (e.g. in an .env file next to this one): Redis refuses clients
# without it, and compose refuses to start without it. Published ports bind to
# CAPSTAN_BIND_ADDRESS, 127.0.0.1 unless set (put a TLS proxy in front for other hosts).
x-capstan-env: &capstan-env
  REDIS_URL: redis://:${CAPSTAN_REDIS_PASSWORD:?set CAPSTAN_REDIS_PASSWORD}@redis:6379/0
  CAPSTAN_DATA_DIR: /data
  CAPSTAN_LOG_LEVEL: info
  CAPSTAN_MAX_TIME_LIMIT_S: "600"
  CAPSTAN_VISIBILITY_TIMEOUT_S: "3600"
  CAPSTAN_MAX_BODY_BYTES: "67108864"
  CAPSTAN_MAX_QUEUED_JOBS_PER_TENANT: "200"
  CAPSTAN_RATE_LIMIT_PER_MINUTE: "1200"
  CAPSTAN_AUTH_FAILURES_PER_MINUTE: "300"
  # /metrics of the APIs answers without a key (Prometheus scrapes inside this network);
  # "true" makes it need an admin key.
  CAPSTAN_METRICS_REQUIRE_ADMIN: "false"

# Workers: the same, plus their Prometheus exporter (not published; scraped in this network).
x-capstan-worker-env: &capstan-worker-env
  <<: *capstan-env
  CAPSTAN_WORKER_METRICS_PORT: "9102"
  CAPSTAN_WORKER_METRICS_HOST: 0.0.0.0

x-capstan-service: &capstan-service
  build: .
  image: capstan:latest
  restart: unless-stopped
  environment: *capstan-env
  volumes:
    - capstan-data:/data
  depends_on:
    redis:
      condition: service_healthy

services:
  redis:
    image: redis:7.2
    command:
      - redis-server
      - --appendonly
      - "yes"
      - --appendfsync
      - everysec
      - --maxmemory-policy
      - noeviction
      - --save
      - ""
      - --requirepass
      - ${CAPSTAN_REDIS_PASSWORD:?set CAPSTAN_REDIS_PASSWORD}
    environment:
      # redis-cli (the health check) reads the password from here
      REDISCLI_AUTH: ${CAPSTAN_REDIS_PASSWORD:?set CAPSTAN_REDIS_PASSWORD}
    volumes:
      - redis-data:/data
    restart: unless-stopped
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 10

  api:
    <<: *capstan-service
    command: ["uvicorn", "--factory", "api.planning_app:create_app", "--host", "0.0.0.0", "--port", "8000", "--no-access-log", "--timeout-graceful-shutdown", "10"]
    ports:
      - "${CAPSTAN_BIND_ADDRESS:-127.0.0.1}:8000:8000"
    healthcheck:
      test: ["CMD", "python", "-c", "import httpx; httpx.get('http://127.0.0.1:8000/livez', timeout=2).raise_for_status()"]
      interval: 10s
      timeout: 5s
      retries: 5

  fitting:
    <<: *capstan-service
    command: ["uvicorn", "--factory", "api.fitting_app:create_app", "--host", "0.0.0.0", "--port", "8001", "--no-access-log", "--timeout-graceful-shutdown", "10"]
    ports:
      - "${CAPSTAN_BIND_ADDRESS:-127.0.0.1}:8001:8001"
    healthcheck:
      test: ["CMD", "python", "-c", "import httpx; httpx.get('http://127.0.0.1:8001/livez', timeout=2).raise_for_status()"]
      interval: 10s
      timeout: 5s
      retries: 5

  worker-planning:
    <<: *capstan-service
    command: ["celery", "-A", "worker.celery_app", "worker", "-Q", "planning", "-c", "2", "-n", "planning@%h", "--without-gossip", "--without-mingle", "-l", "info"]
    environment: *capstan-worker-env
    # SIGTERM hands running plans back at once (their solutions kept, the next attempt
    # resumes from the best cost); an anatomy preparation runs to its end, seconds at the
    # upload caps (bench/anatomy_prep.py), and one cut short is re-sent by the reaper once
    # its lease lapses.
    stop_grace_period: 120s
    healthcheck:
      test: ["CMD", "python", "-m", "worker.healthcheck", "planning"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 120s

  worker-fitting:
    <<: *capstan-service
    command: ["celery", "-A", "worker.celery_app", "worker", "-Q", "fitting", "-c", "1", "-n", "fitting@%h", "--without-gossip", "--without-mingle", "-l", "info"]
    environment: *capstan-worker-env
    # SIGTERM hands a running fit back at once (see worker/tasks_fitting.py)
    stop_grace_period: 30s
    healthcheck:
      test: ["CMD", "python", "-m", "worker.healthcheck", "fitting"]
      interval: 10s
      timeout: 5s
      retries: 5
      start_period: 120s

volumes:
  redis-data:
  capstan-data:
