"""How a full Redis's refusals are recognised and waited out, against a private real Redis
(its ``maxmemory`` is changed here, which the session's Redis must never see)."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
import redis

from services.stores.embedded import EmbeddedRedis
from services.stores.redis_conn import is_storage_full
from worker.broker import FULL_RETRY_CAP_S, FULL_RETRY_FIRST_S, retry_while_full


@pytest.fixture(scope="module")
def full_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[redis.Redis]:
    server = EmbeddedRedis(Path(tmp_path_factory.mktemp("full-errors-redis")))
    server.start()
    client = redis.Redis.from_url(server.url, decode_responses=True)
    client.set("kept", "1")
    yield client
    client.close()
    server.stop()


def _refusal(call: object) -> Exception:
    assert callable(call)
    with pytest.raises(redis.RedisError) as info:
        call()
    return info.value


def test_plain_and_scripted_refusals_are_storage_full_and_other_errors_are_not(
    full_client: redis.Redis,
) -> None:
    full_client.config_set("maxmemory", 1)
    try:
        assert is_storage_full(_refusal(lambda: full_client.set("new", "v")))
        assert is_storage_full(_refusal(lambda: full_client.incr("counter")))
        # A script is refused at its first write, quoted inside a generic ResponseError.
        script = "redis.call('GET', KEYS[1]) redis.call('SET', KEYS[1], 'v') return 1"
        scripted = _refusal(lambda: full_client.eval(script, 1, "scripted"))
        assert type(scripted) is redis.exceptions.ResponseError
        assert is_storage_full(scripted)
        assert full_client.get("scripted") is None
        assert full_client.get("kept") == "1"  # reads still work
    finally:
        full_client.config_set("maxmemory", 0)
    assert not is_storage_full(_refusal(lambda: full_client.lpush("kept", "x")))  # WRONGTYPE


def test_retry_while_full_backs_off_until_memory_is_back(full_client: redis.Redis) -> None:
    full_client.config_set("maxmemory", 1)
    slept: list[float] = []

    def sleep(delay_s: float) -> None:
        slept.append(delay_s)
        if len(slept) == 8:  # the operator frees memory
            full_client.config_set("maxmemory", 0)

    try:
        result = retry_while_full(
            lambda: full_client.set("waited", "v"), "test", stopping=lambda: False, sleep=sleep
        )
    finally:
        full_client.config_set("maxmemory", 0)
    assert result is True and full_client.get("waited") == "v"
    expected = [min(FULL_RETRY_FIRST_S * 2**i, FULL_RETRY_CAP_S) for i in range(8)]
    assert slept == pytest.approx(expected)


def test_retry_while_full_gives_up_when_stopping_and_never_retries_other_errors(
    full_client: redis.Redis,
) -> None:
    full_client.config_set("maxmemory", 1)
    try:
        with pytest.raises(redis.exceptions.OutOfMemoryError):
            retry_while_full(
                lambda: full_client.set("stopping", "v"), "test", stopping=lambda: True
            )
    finally:
        full_client.config_set("maxmemory", 0)
    slept: list[float] = []
    with pytest.raises(redis.exceptions.ResponseError):
        retry_while_full(
            lambda: full_client.lpush("kept", "x"),
            "test",
            stopping=lambda: False,
            sleep=slept.append,
        )
    assert slept == []
