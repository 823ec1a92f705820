"""An independent gRPC peer: Python grpcio with stubs generated from our
.proto. Checks health and reflection, streams an episode, sends one bad
observation, and prints one JSON line with what it saw."""

import argparse
import json
import pathlib
import sys
import tempfile

import grpc
from grpc_health.v1 import health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection_pb2, reflection_pb2_grpc
from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def stubs():
    out = tempfile.mkdtemp(prefix="fibvla-grpc-")
    proto_dir = ROOT / "proto"
    rc = protoc.main(["protoc", f"-I{proto_dir}", f"--python_out={out}", f"--grpc_python_out={out}", str(proto_dir / "fibvla/v1/policy.proto")])
    if rc != 0:
        sys.exit(f"protoc failed ({rc})")
    sys.path.insert(0, out)
    from fibvla.v1 import policy_pb2, policy_pb2_grpc  # noqa: E402

    return policy_pb2, policy_pb2_grpc


def observation(pb, session, info, step):
    w, h = 40, 30
    pixels = bytearray(w * h * 3)
    x0 = (step * 2) % (w - 6)
    for y in range(10, 16):
        for x in range(x0, x0 + 6):
            i = (y * w + x) * 3
            pixels[i : i + 3] = b"\xe0\xc0\x30"
    images = [pb.Image(camera=c, width=w, height=h, raw_rgb=bytes(pixels)) for c in info.cameras]
    return pb.Observation(session_id=session, step=step, images=images, state=[0.1 * step] * info.state_dim)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--steps", type=int, default=30)
    args = ap.parse_args()
    pb, pb_grpc = stubs()
    channel = grpc.insecure_channel(args.server)
    grpc.channel_ready_future(channel).result(timeout=30)

    health = health_pb2_grpc.HealthStub(channel).Check(health_pb2.HealthCheckRequest(service="fibvla.v1.Policy"), timeout=10)
    refl = reflection_pb2_grpc.ServerReflectionStub(channel)
    services = []
    for resp in refl.ServerReflectionInfo(iter([reflection_pb2.ServerReflectionRequest(list_services="")]), timeout=10):
        services = [s.name for s in resp.list_services_response.service]

    stub = pb_grpc.PolicyStub(channel)
    opened = stub.OpenSession(pb.OpenSessionRequest(instruction="python peer"), timeout=30)
    info = opened.info
    session = opened.session_id
    chunks = stub.Stream(iter([observation(pb, session, info, t) for t in range(args.steps)]), timeout=120)
    steps = []
    for c in chunks:
        assert len(c.actions) == c.horizon * c.action_dim, "chunk shape"
        steps.append(c.start_step)
    bad = observation(pb, session, info, args.steps + 1)
    bad.state[0] = float("nan")
    try:
        stub.Infer(bad, timeout=30)
        bad_code = "OK"
    except grpc.RpcError as e:
        bad_code = e.code().name
    stub.CloseSession(pb.CloseSessionRequest(session_id=session), timeout=10)
    print(json.dumps({"health": health_pb2.HealthCheckResponse.ServingStatus.Name(health.status), "services": services,
                      "chunk_steps": steps, "bad_code": bad_code, "cameras": list(info.cameras)}))


if __name__ == "__main__":
    main()
