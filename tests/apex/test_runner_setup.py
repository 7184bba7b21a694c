"""Runner setup without a Ray runtime: address checks and loopback settings."""

from __future__ import annotations

import dataclasses
import socket

import pytest

from apex_pong.apex.runner import LOOPBACK_ENV, _split_address, check_ray_address
from apex_pong.config import TrainConfig


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_unset_address_is_fine():
    check_ray_address(TrainConfig())


def test_unreachable_address_names_it():
    address = f"127.0.0.1:{_closed_port()}"
    with pytest.raises(ValueError, match=rf"ray_address='{address}' is unreachable") as info:
        check_ray_address(dataclasses.replace(TrainConfig(), ray_address=address))
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("address", ["nohost", "127.0.0.1:", "127.0.0.1:99999", ":6379"])
def test_malformed_address(address):
    with pytest.raises(ValueError, match="is invalid; allowed: HOST:PORT"):
        _split_address(address)


def test_listening_address_passes():
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        port = server.getsockname()[1]
        check_ray_address(dataclasses.replace(TrainConfig(), ray_address=f"127.0.0.1:{port}"))
        check_ray_address(dataclasses.replace(TrainConfig(), ray_address=f"ray://127.0.0.1:{port}"))


def test_loopback_setting_is_the_documented_one():
    assert LOOPBACK_ENV == {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
