"""The gRPC contract from another language: health, reflection, and the episode API,
against the built lavira-server binary (LAVIRA_TEST_GRPC names its address)."""
import os

import grpc
import pytest
from google.rpc import error_details_pb2
from grpc_health.v1 import health_pb2, health_pb2_grpc
from google.protobuf.descriptor_pool import DescriptorPool
from grpc_reflection.v1alpha import reflection_pb2
from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
    ProtoReflectionDescriptorDatabase,
)
from grpc_status import rpc_status

from lavira_client import NavigationClient, pb

TARGET = os.environ.get("LAVIRA_TEST_GRPC", "127.0.0.1:50051")


@pytest.fixture(scope="module")
def channel():
    ch = grpc.insecure_channel(TARGET)
    grpc.channel_ready_future(ch).result(timeout=30)
    yield ch
    ch.close()


def test_health_reports_serving(channel):
    stub = health_pb2_grpc.HealthStub(channel)
    resp = stub.Check(health_pb2.HealthCheckRequest(service="lavira.v1.Navigation"))
    assert resp.status == health_pb2.HealthCheckResponse.SERVING


def _reflection(channel, request):
    # The server registers reflection v1; grpcio ships the v1alpha stubs, which the
    # server also answers when asked on the v1 method path. Try v1 first.
    method = "/grpc.reflection.v1.ServerReflection/ServerReflectionInfo"
    call = channel.stream_stream(
        method,
        request_serializer=reflection_pb2.ServerReflectionRequest.SerializeToString,
        response_deserializer=reflection_pb2.ServerReflectionResponse.FromString,
    )
    return next(iter(call(iter([request]))))


def test_reflection_lists_the_services(channel):
    resp = _reflection(channel, reflection_pb2.ServerReflectionRequest(list_services=""))
    names = {s.name for s in resp.list_services_response.service}
    assert "lavira.v1.Navigation" in names
    assert "grpc.health.v1.Health" in names


def test_grpcio_reflection_lists_and_describes_the_services(channel):
    # grpcio-reflection's own client, as Python tooling uses it: it speaks
    # grpc.reflection.v1alpha only, which the server serves beside v1.
    db = ProtoReflectionDescriptorDatabase(channel)
    services = set(db.get_services())
    assert "lavira.v1.Navigation" in services
    assert "grpc.health.v1.Health" in services
    pool = DescriptorPool(db)
    navigation = pool.FindServiceByName("lavira.v1.Navigation")
    assert "Observe" in {m.name for m in navigation.methods}


def test_reflection_serves_the_descriptor(channel):
    resp = _reflection(
        channel, reflection_pb2.ServerReflectionRequest(file_containing_symbol="lavira.v1.Navigation")
    )
    assert resp.file_descriptor_response.file_descriptor_proto, "no descriptor returned"


def test_episode_round_trip_and_errors():
    client = NavigationClient(TARGET, "dev-key")
    ep = client.create_episode("walk past the sofa and stop at the fridge")
    assert ep.id
    assert [v.name for v in ep.config.rig.views] == ["front", "left", "right", "back"]
    assert client.get_episode(ep.id).id == ep.id
    # Unset when the request leaves it: the model calls' `user` is then the episode id.
    assert not ep.config.HasField("model_user")
    assert ep.created_at_unix_s > 0 and ep.updated_at_unix_s >= ep.created_at_unix_s
    with pytest.raises(grpc.RpcError) as err:
        client.create_episode("")
    assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "instruction" in err.value.details()
    # The field for programs: a google.rpc.BadRequest in grpc-status-details-bin.
    status = rpc_status.from_call(err.value)
    assert status is not None
    bad_request = error_details_pb2.BadRequest()
    assert status.details[0].Unpack(bad_request)
    assert [v.field for v in bad_request.field_violations] == ["instruction"]
    bad = NavigationClient(TARGET, "not-a-key")
    with pytest.raises(grpc.RpcError) as err:
        bad.get_episode(ep.id)
    assert err.value.code() == grpc.StatusCode.UNAUTHENTICATED
    assert client.end_episode(ep.id).status == pb.EPISODE_STATUS_ENDED
    client.close()
