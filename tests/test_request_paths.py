"""bench/request_paths.py's options answer with decisions the edge verified, or not at all: its numbers
are of checked answers, from a server in another process."""

from __future__ import annotations

import pytest

from bench.request_paths import one_run
from services.signing import new_private_key

# A JPEG's start and end markers are all the bench's server looks at (it answers without decoding).
JPEG = b"\xff\xd8" + bytes(2000) + b"\xff\xd9"


@pytest.mark.timeout(90)
def test_every_option_answers_every_request_peer_to_peer() -> None:
    run = one_run(JPEG, ["peer"], count=4, block=2)
    assert set(run) == {"ws", "ws_signed", "query/peer", "query_first/peer", "pubsub/peer"}
    for name, stats in run.items():
        assert stats["failures"] == 0, name
        assert stats["n"] == 4, name
        assert stats["duplicates"] == 0, name


@pytest.mark.timeout(90)
def test_a_server_signing_with_an_unpinned_key_gets_no_answer_through() -> None:
    run = one_run(JPEG, ["peer"], count=2, block=2, key=new_private_key())
    assert run["ws"]["failures"] == 0  # the unsigned baseline checks nothing
    for name in ("ws_signed", "query/peer", "query_first/peer", "pubsub/peer"):
        assert run[name]["n"] == 0, name
        assert run[name]["failures"] == 2, name
        assert run[name]["refused"] >= 2, name  # each answer was read and refused, not lost
