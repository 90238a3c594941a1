"""The BiliVLA wire contract: protobuf messages generated from ``protos/bilivla/v1/bilivla.proto``.

Import the messages as ``from protos import pb`` and use ``pb.Observation``, ``pb.Decision`` ….
The generated module is committed; ``tests/test_protos.py`` regenerates it and fails on any drift.
"""

from protos.bilivla.v1 import bilivla_pb2 as pb

__all__ = ["pb"]
