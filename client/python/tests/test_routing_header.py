"""The client names the episode of every call about one in the `x-lavira-episode` metadata,
which the load balancer routes on (docker/nginx.conf): checked against a recording server."""
from concurrent import futures

import grpc
import pytest

from lavira_client import EPISODE_HEADER, NavigationClient, pb
from lavira_client import pb_grpc


class Recording(pb_grpc.NavigationServicer):
    """Answers every call with an empty message, noting its method and episode header."""

    def __init__(self):
        self.seen = []

    def _saw(self, method, context):
        header = dict(context.invocation_metadata()).get(EPISODE_HEADER)
        self.seen.append((method, header))

    def CreateEpisode(self, request, context):
        self._saw("CreateEpisode", context)
        return pb.Episode()

    def GetEpisode(self, request, context):
        self._saw("GetEpisode", context)
        return pb.Episode()

    def EndEpisode(self, request, context):
        self._saw("EndEpisode", context)
        return pb.Episode()

    def Observe(self, request, context):
        self._saw("Observe", context)
        return pb.ObserveResponse()

    def Drive(self, request_iterator, context):
        self._saw("Drive", context)
        for r in request_iterator:
            yield pb.ObserveResponse(sequence=r.sequence)

    def GetTrace(self, request, context):
        self._saw("GetTrace", context)
        return pb.Trace()

    def GetMap(self, request, context):
        self._saw("GetMap", context)
        return pb.MapImage()

    def GetUsage(self, request, context):
        self._saw("GetUsage", context)
        return pb.UsageReport()


@pytest.fixture()
def recording():
    servicer = Recording()
    server = grpc.server(futures.ThreadPoolExecutor(max_workers=2))
    pb_grpc.add_NavigationServicer_to_server(servicer, server)
    port = server.add_insecure_port("127.0.0.1:0")
    server.start()
    yield servicer, f"127.0.0.1:{port}"
    server.stop(None)


def test_every_call_about_an_episode_names_it(recording):
    servicer, target = recording
    client = NavigationClient(target, "k")
    client.create_episode("walk to the sofa")
    client.usage()
    client.get_episode("ep-1")
    client.observe(pb.ObserveRequest(episode_id="ep-1", sequence=0))
    answers = list(
        client.drive(pb.ObserveRequest(episode_id="ep-1", sequence=s) for s in (1, 2))
    )
    assert [a.sequence for a in answers] == [1, 2]
    client.trace("ep-1")
    client.map("ep-1")
    client.usage("ep-1")
    client.end_episode("ep-1")
    client.close()
    assert servicer.seen == [
        ("CreateEpisode", None),
        ("GetUsage", None),
        ("GetEpisode", "ep-1"),
        ("Observe", "ep-1"),
        ("Drive", "ep-1"),
        ("GetTrace", "ep-1"),
        ("GetMap", "ep-1"),
        ("GetUsage", "ep-1"),
        ("EndEpisode", "ep-1"),
    ]
