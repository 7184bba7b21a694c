"""The store's messages never show the Redis password (no server: a fake client stands in)."""

from __future__ import annotations

import pytest
import redis

from apex_pong.store import redis_store
from apex_pong.store.redis_store import RedisStore

SECRET = "s3cret-pw"
URL = f"redis://:{SECRET}@127.0.0.1:6399/0"
ROW = dict.fromkeys(redis_store.EPISODE_FIELDS, 1)


class _Pipeline:
    def __init__(self, client):
        self.client = client

    def xadd(self, *args, **kwargs):
        pass

    def execute(self):
        if self.client.down:
            # What a client may say: redis-py messages can carry the address it was given.
            raise redis.ConnectionError(f"Error 111 connecting to {URL}. Connection refused.")
        return []


class _Client:
    """Answers PING; every write fails while ``down``."""

    def __init__(self):
        self.down = False

    def ping(self):
        return True

    def register_script(self, script):
        return lambda keys, args: 1

    def pipeline(self, transaction=False):
        return _Pipeline(self)

    def hset(self, *args, **kwargs):
        if self.down:
            raise redis.ConnectionError(f"lost {URL} (password {SECRET})")

    def close(self):
        pass


@pytest.fixture
def store(monkeypatch):
    client = _Client()
    monkeypatch.setattr(redis.Redis, "from_url", staticmethod(lambda *a, **k: client))
    made = RedisStore(URL, "run")
    made._retry_s = 0.0
    return made, client


def test_outage_and_recovery_messages_show_the_url_redacted(store, capsys, monkeypatch):
    made, client = store
    client.down = True
    made.send_episode(ROW)  # fails: the outage warning
    monkeypatch.setattr(made, "_retry_at", 0.0)
    client.down = False
    made.send_episode(ROW)  # works again: the recovery message
    err = capsys.readouterr().err
    assert "failed" in err and "answers again" in err
    assert SECRET not in err
    assert made.shown_url in err and "***" in made.shown_url


def test_final_state_warning_hides_the_password(store, capsys):
    made, client = store
    client.down = True
    made.finish({"env_steps": 1, "learner_updates": 0})
    err = capsys.readouterr().err
    assert "run state not written" in err and SECRET not in err


def test_every_message_of_the_store_module_uses_the_redacted_url():
    """No f-string of the store prints ``self.url`` (the one that holds the password)."""
    import ast
    import inspect

    tree = ast.parse(inspect.getsource(redis_store))
    printed = [
        node
        for node in ast.walk(tree)
        if isinstance(node, ast.JoinedStr)
        and any(
            isinstance(v, ast.FormattedValue)
            and "url" in ast.unparse(v.value)
            and "shown" not in ast.unparse(v.value)
            for v in node.values
        )
    ]
    assert not printed, [ast.unparse(node) for node in printed]


def test_shared_medium_warning_hides_the_password(store, capsys, tmp_path):
    """The runner's medium clock warns with the store's redaction when Redis goes away."""
    from apex_pong.apex.shared_medium import MediumClock, MediumWalk

    made, client = store
    client.down = True
    clock = MediumClock(MediumWalk("random_walk", 1.0, 0.05, 0), 2, 1, tmp_path / "medium.csv", store=made)
    clock.chunk_done(0, [0, 3], 8)
    clock.close()
    err = capsys.readouterr().err
    assert "no longer goes to Redis" in err and SECRET not in err
