"""Shared test fixtures. Loopback only: no test sends traffic to any address but 127.0.0.1."""

import os
import socket

os.environ.setdefault("MAVLINK20", "1")  # before any pymavlink import: MAVLink 2 message classes
os.environ.setdefault("MPLBACKEND", "Agg")

import pytest


def free_port(kind: int = socket.SOCK_DGRAM) -> int:
    """A port on 127.0.0.1 that is free right now (UDP by default; pass socket.SOCK_STREAM for TCP)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def udp_port() -> int:
    return free_port()
