"""An independent gRPC peer: Python grpcio with stubs generated from our
.proto. Checks health and reflection, streams an episode, sends one bad
observation, and prints one JSON line with what it saw."""

import argparse
import json

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from peer_common import compile_proto, observation


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    pb, pb_grpc = compile_proto(grpc=True)
    channel = grpc.insecure_channel(args.server)
    grpc.channel_ready_future(channel).result(timeout=30)

    health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service="fibvla.v1.Policy"), timeout=10)
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    services = []
    for resp in refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10):
        services = [s.name for s in resp.list_services_response.service]

    stub = pb_grpc.PolicyStub(channel)
    opened, call = stub.OpenSession.with_call(pb.OpenSessionRequest(instruction="python peer", every_chunk=True), timeout=30)
    info = opened.info
    session = opened.session_id
    # What a balancer keeps the session's calls together by (docs/fleet.md).
    reply_headers = dict(call.initial_metadata())
    sticky = (("x-fibvla-session", session),)
    chunks = stub.Stream(iter([observation(pb, session, info, t) for t in range(args.steps)]), timeout=120,
                         metadata=sticky)
    steps = []
    for c in chunks:
        assert len(c.actions) == c.horizon * c.action_dim, "chunk shape"
        steps.append(c.start_step)
    bad = observation(pb, session, info, args.steps + 1)
    bad.state[0] = float("nan")
    try:
        stub.Infer(bad, timeout=30, metadata=sticky)
        bad_code = "OK"
    except grpc.RpcError as e:
        bad_code = e.code().name
    stub.CloseSession(pb.CloseSessionRequest(session_id=session), timeout=10, metadata=sticky)
    print(json.dumps({"health": health_pb2.HealthCheckResponse.ServingStatus.Name(health.status), "services": services,
                      "chunk_steps": steps, "bad_code": bad_code, "cameras": list(info.cameras),
                      "session_header": reply_headers.get("x-fibvla-session") == session,
                      "replica_header": reply_headers.get("x-fibvla-replica", "")}))


if __name__ == "__main__":
    main()
