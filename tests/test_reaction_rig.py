"""bench.reaction_rig, small: the edge's safety reactions timed with the edge agent in a process of its own
(CAN over socketcand, the camera from a frame ring, Zenoh through a router) and the simulated world in this
one. Checks what the benchmark counts, never its times (those are ``make bench``'s)."""

from __future__ import annotations

import pytest

from bench.loop_latency import bench_deadline_miss, bench_wall_contact

pytestmark = pytest.mark.slow


def test_deadline_misses_are_timed_to_the_drive_from_an_edge_process_of_its_own() -> None:
    result = bench_deadline_miss(trials=5)
    # Every step's request failed (the server never answers) and its fallback reached the drive.
    assert result["request_ended"]["n"] >= 4
    assert result["n"] >= 4
    assert result["simulated_modules_in_edge"] == []  # nothing simulated ran in the edge's process


def test_wall_contact_reactions_are_timed_to_the_drive_from_an_edge_process_of_its_own() -> None:
    result = bench_wall_contact(trials=3)
    # Each contact onset seen in the ring's frames and answered with a backward set-point the drive accepted.
    assert result["n"] == 3
    assert result["simulated_modules_in_edge"] == []
