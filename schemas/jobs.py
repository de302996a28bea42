"""What the plan and fit job resources share on the wire: a ``done`` flag, a structured error
beside the free-text message, and RFC 3339 timestamps beside the epoch seconds.

Clients written against long-running-operation conventions poll until ``done`` and switch on
``error.type`` rather than parsing messages; clients written earlier read the epoch floats and
``message``, which stay.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any, overload

from pydantic import BaseModel, ConfigDict, Field

PROBLEM_BASE = "https://capstan.dev/problems/"
"""Namespace of every error ``type`` URI: HTTP problems (api/problems.py) and job errors alike,
so one kind (``internal-error``) means the same thing in both."""

JOB_ERROR_TITLES = {
    "plan-failed": "Planning job failed",
    "dataset-not-found": "Dataset not found",
    "dataset-corrupt": "Stored dataset unreadable",
    "fit-error": "Fit failed",
    "not-converged": "Fit did not converge",
    "time-limit": "Time limit reached",
    "parameter-set-conflict": "Parameter set conflict",
    "queue-unavailable": "Job queue unavailable",
    "worker-lost": "Worker lost",
    "internal-error": "Internal error",
}
"""Short human titles of the job error kinds (a kind not listed gets its name as title)."""


class JobError(BaseModel):
    """Why a job failed, shaped like an RFC 9457 problem."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    type: str = Field(description="Stable URI to switch on: PROBLEM_BASE + the error kind.")
    title: str = Field(description="Short summary of the kind, the same for every job.")
    detail: str = Field(description="What happened to this job.")


def job_error_fields(kind: str, detail: str) -> dict[str, str]:
    """``type``, ``title`` and ``detail`` for a job error of ``kind``."""
    title = JOB_ERROR_TITLES.get(kind) or kind.replace("-", " ").capitalize()
    return {"type": PROBLEM_BASE + kind, "title": title, "detail": detail}


def job_error(kind: str, detail: str) -> JobError:
    return JobError(**job_error_fields(kind, detail))


@overload
def rfc3339(epoch_s: float) -> str: ...
@overload
def rfc3339(epoch_s: None) -> None: ...
@overload
def rfc3339(epoch_s: float | None) -> str | None: ...
def rfc3339(epoch_s: float | None) -> str | None:
    """UTC RFC 3339 with milliseconds (``2026-12-20T10:34:04.123Z``); None stays None."""
    if epoch_s is None:
        return None
    moment = datetime.fromtimestamp(epoch_s, UTC)
    return moment.isoformat(timespec="milliseconds").replace("+00:00", "Z")


def with_rfc3339(data: Any, *names: str) -> Any:
    """``data`` (a model's raw input) with ``<name>_rfc3339`` set from each epoch field
    ``<name>``; anything but a mapping passes through."""
    if not isinstance(data, dict):
        return data
    out = dict(data)
    for name in names:
        value = out.get(name)
        out[f"{name}_rfc3339"] = None if value is None else rfc3339(float(value))
    return out
