"""Shared fixtures: a real Zenoh router on loopback and client sessions against it."""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest
import zenoh

from services.processes import free_port
from services.zenoh_session import client_config, open_session, router_config


@pytest.fixture
def router_port() -> Iterator[int]:
    """A Python Zenoh session in router mode on a free loopback port (same routing as zenohd)."""
    port = free_port()
    router = open_session(router_config(port))
    try:
        yield port
    finally:
        router.close()


@pytest.fixture
def zsession(router_port: int) -> Iterator[Callable[[], zenoh.Session]]:
    """Factory of client sessions against the router; all are closed at the end of the test."""
    sessions: list[zenoh.Session] = []

    def make() -> zenoh.Session:
        session = open_session(client_config(router_port))
        sessions.append(session)
        return session

    try:
        yield make
    finally:
        for session in reversed(sessions):
            session.close()


@pytest.fixture
def edge_threads() -> Iterator[None]:
    """The test's threads (and the master's and drives' threads it starts) at the edge process's
    priority, as in production (tests.waiting.edge_priority)."""
    from tests.waiting import edge_priority

    with edge_priority():
        yield
