# One image for every Capstan service; docker-compose.yml picks the command. It installs only
# the run-time lock (tests, linters and type checks are in requirements-dev.lock), every file
# checked against the lock's hashes (tools/lock.py writes them).
FROM python:3.11-slim

LABEL org.opencontainers.image.title="capstan" \
      org.opencontainers.image.description="Force-aware planning backend for robotic steerable needles" \
      org.opencontainers.image.version="0.1.0"

ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    CAPSTAN_DATA_DIR=/data \
    NUMBA_CACHE_DIR=/data/numba-cache

WORKDIR /app
COPY requirements.lock pyproject.toml README.md ./
RUN pip install --require-hashes -r requirements.lock
COPY services ./services
COPY api ./api
COPY worker ./worker
COPY schemas ./schemas
COPY examples ./examples
RUN pip install --no-deps . \
    && useradd --create-home --uid 10001 capstan \
    && mkdir -p /data && chown capstan /data

USER capstan
VOLUME ["/data"]
EXPOSE 8000 8001
# Default: the planning API. Workers: celery -A worker.celery_app worker -Q planning
CMD ["uvicorn", "--factory", "api.planning_app:create_app", "--host", "0.0.0.0", "--port", "8000"]
