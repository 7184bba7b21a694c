"""The run's shared state outside any one process (docs/reference.md): Redis, msgpack on the wire."""

from apex_pong.store.redis_store import EPISODE_FIELDS, RedisStore, open_store

__all__ = ["EPISODE_FIELDS", "RedisStore", "open_store"]
