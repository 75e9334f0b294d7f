"""A small Python client for the LaViRA navigation service (gRPC, package lavira.v1)."""
from __future__ import annotations

import os
import sys

_GEN = os.path.join(os.path.dirname(__file__), "generated")
if _GEN not in sys.path:
    sys.path.insert(0, _GEN)

import grpc  # noqa: E402

from lavira.v1 import navigation_pb2 as pb  # noqa: E402
from lavira.v1 import navigation_pb2_grpc as pb_grpc  # noqa: E402

__all__ = ["EPISODE_HEADER", "NavigationClient", "pb", "pb_grpc"]

# The metadata key naming the episode a call is about, sent with every such call: a load
# balancer in front of several replicas routes on it (docker/nginx.conf), since the id is
# otherwise inside the protobuf body. Servers ignore it.
EPISODE_HEADER = "x-lavira-episode"


class NavigationClient:
    """Typed wrapper over the generated stub: carries the key on every call, and the
    episode's id (EPISODE_HEADER) on every call about an episode."""

    def __init__(self, target: str, key: str, *, secure: bool = False, max_message_mb: int = 64):
        options = [
            ("grpc.max_send_message_length", max_message_mb << 20),
            ("grpc.max_receive_message_length", max_message_mb << 20),
        ]
        if secure:
            self.channel = grpc.secure_channel(target, grpc.ssl_channel_credentials(), options)
        else:
            self.channel = grpc.insecure_channel(target, options)
        self.stub = pb_grpc.NavigationStub(self.channel)
        self._metadata = (("authorization", f"Bearer {key}"),)

    def _for(self, episode_id: str):
        """The metadata of a call about `episode_id` (none added for an empty id)."""
        if not episode_id:
            return self._metadata
        return self._metadata + ((EPISODE_HEADER, episode_id),)

    def close(self) -> None:
        self.channel.close()

    def create_episode(self, instruction: str, **fields) -> "pb.Episode":
        return self.stub.CreateEpisode(
            pb.CreateEpisodeRequest(instruction=instruction, **fields), metadata=self._metadata
        )

    def get_episode(self, episode_id: str) -> "pb.Episode":
        return self.stub.GetEpisode(
            pb.GetEpisodeRequest(episode_id=episode_id), metadata=self._for(episode_id)
        )

    def end_episode(self, episode_id: str) -> "pb.Episode":
        return self.stub.EndEpisode(
            pb.EndEpisodeRequest(episode_id=episode_id), metadata=self._for(episode_id)
        )

    def observe(self, request: "pb.ObserveRequest") -> "pb.ObserveResponse":
        return self.stub.Observe(request, metadata=self._for(request.episode_id))

    def drive(self, requests):
        """The Drive stream: `requests` (an iterator of ObserveRequest of one episode) in,
        one ObserveResponse per observation out, in order. The stream is routed by the
        first observation's episode, so the iterator is read once before the call."""
        requests = iter(requests)
        first = next(requests, None)
        if first is None:
            return iter(())

        def all_requests():
            yield first
            yield from requests

        return self.stub.Drive(all_requests(), metadata=self._for(first.episode_id))

    def trace(self, episode_id: str) -> "pb.Trace":
        return self.stub.GetTrace(
            pb.GetTraceRequest(episode_id=episode_id), metadata=self._for(episode_id)
        )

    def map(self, episode_id: str) -> "pb.MapImage":
        return self.stub.GetMap(
            pb.GetMapRequest(episode_id=episode_id), metadata=self._for(episode_id)
        )

    def usage(self, episode_id: str = "") -> "pb.UsageReport":
        return self.stub.GetUsage(
            pb.GetUsageRequest(episode_id=episode_id), metadata=self._for(episode_id)
        )
