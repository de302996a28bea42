"""Logs and traces of every Capstan process: one JSON log pipeline (``logs``) and the
OpenTelemetry set-up (``tracing``), shared by the APIs and the workers."""
