"""Redis URLs are read strictly: ``redis://HOST:PORT/abc`` is refused, not database 0.

redis-py ignores a path it cannot read as a number (``/abc`` wrote to database 0 without a
word); a negative database failed only at the server. Here a URL's database (its path or
``?db=``) and port are checked before anything connects, naming the value and what is allowed.
"""

from __future__ import annotations

import pytest

from apex_pong.cli import main
from apex_pong.config import TrainConfig
from apex_pong.config.urls import check_redis_url, redis_db

GOOD = [
    ("redis://127.0.0.1:6379/0", 0),
    ("redis://127.0.0.1:6379/15", 15),
    ("redis://127.0.0.1:6379", 0),
    ("redis://127.0.0.1:6379/", 0),
    ("redis://h", 0),
    ("rediss://cache:6380/1", 1),
    ("redis://:pw@redis:6379/2", 2),
    ("redis://user:pw@[::1]:6379/3", 3),
    ("redis://127.0.0.1:6379?db=4", 4),
    ("redis://127.0.0.1:6379/4?db=4", 4),
    ("unix:///tmp/redis.sock", 0),
    ("unix:///tmp/redis.sock?db=5", 5),
]

BAD = [
    ("redis://127.0.0.1:6379/abc", r"database 'abc'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379/-1", r"database '-1'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379/1.5", r"database '1.5'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379/0/x", r"database '0/x'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379?db=abc", r"database 'abc'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379?db=-2", r"database '-2'.*allowed: an integer >= 0"),
    ("unix:///tmp/redis.sock?db=x", r"database 'x'.*allowed: an integer >= 0"),
    ("redis://127.0.0.1:6379/1?db=2", r"database.*given twice.*allowed: one"),
    ("redis://127.0.0.1:abc/0", r"port.*allowed: an integer in 1\.\.65535"),
    ("redis://127.0.0.1:0/0", r"port.*allowed: an integer in 1\.\.65535"),
    ("redis://127.0.0.1:70000/0", r"port.*allowed: an integer in 1\.\.65535"),
    ("redis://:6379/0", r"no host.*allowed: redis://HOST:PORT/DB"),
    ("unix://", r"no socket path.*allowed: unix://PATH"),
]


@pytest.mark.parametrize(("url", "db"), GOOD)
def test_urls_that_name_a_database(url, db):
    assert check_redis_url(url) == url
    assert redis_db(url) == db
    assert TrainConfig(redis_url=url).validate().redis_url == url


@pytest.mark.parametrize(("url", "message"), BAD)
def test_urls_that_do_not(url, message):
    with pytest.raises(ValueError, match=rf"redis_url=.*{message}"):
        check_redis_url(url)
    with pytest.raises(ValueError, match=rf"redis_url=.*{message}"):
        TrainConfig(redis_url=url).validate()


def test_a_refused_url_hides_its_password():
    with pytest.raises(ValueError) as refused:
        check_redis_url("redis://:hunter2@127.0.0.1:6379/abc")
    assert "hunter2" not in str(refused.value) and ":***@" in str(refused.value)


def test_the_cli_refuses_a_url_with_a_bad_database(tmp_path, capsys):
    code = main(["train", "--run-dir", str(tmp_path / "r"), "--redis-url", "redis://127.0.0.1:6379/abc"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "database 'abc'" in err[0] and "allowed: an integer >= 0" in err[0]
    assert not (tmp_path / "r").exists()
