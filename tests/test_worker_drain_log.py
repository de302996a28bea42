"""A job handed back on shutdown is the planned drain, not an error: Celery's task-trace
logger keeps the line (and its reason) but not a traceback; real errors keep theirs."""

from __future__ import annotations

import logging

import pytest
from celery.app.trace import logger as trace_logger
from celery.exceptions import Reject

import worker.celery_app  # noqa: F401 - installs the filter on Celery's trace logger


def _log_raised(exc: Exception) -> None:
    try:
        raise exc
    except Exception:
        trace_logger.warning("Task capstan.fitting.run_fit[f1] %s", exc, exc_info=True)


def test_a_hand_back_is_logged_without_a_traceback(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger=trace_logger.name):
        _log_raised(Reject("worker shutting down; fit handed back", requeue=True))
    assert "fit handed back" in caplog.text
    assert "Traceback" not in caplog.text and caplog.records[-1].exc_info is None


def test_any_other_exception_keeps_its_traceback(caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger=trace_logger.name):
        _log_raised(RuntimeError("boom"))
    assert "Traceback" in caplog.text and "RuntimeError: boom" in caplog.text
