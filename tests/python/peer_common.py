"""What the Python gRPC and Zenoh peers share: the protobuf modules compiled
from proto/ with grpcio-tools, the synthetic observation both send (the
same frames as `python_observation` in tests/integration/zenoh.rs), and the
Zenoh peers' session.
"""

import json
import pathlib
import sys
import tempfile

from grpc_tools import protoc

ROOT = pathlib.Path(__file__).resolve().parents[2]


def compile_proto(grpc: bool):
    """Returns `policy_pb2` (and `policy_pb2_grpc` when `grpc`)."""
    out = tempfile.mkdtemp(prefix="fibvla-proto-")
    proto_dir = ROOT / "proto"
    args = ["protoc", f"-I{proto_dir}", f"--python_out={out}"]
    if grpc:
        args.append(f"--grpc_python_out={out}")
    rc = protoc.main(args + [str(proto_dir / "fibvla/v1/policy.proto")])
    if rc != 0:
        sys.exit(f"protoc failed ({rc})")
    sys.path.insert(0, out)
    from fibvla.v1 import policy_pb2  # noqa: E402

    if not grpc:
        return policy_pb2
    from fibvla.v1 import policy_pb2_grpc  # noqa: E402

    return policy_pb2, policy_pb2_grpc


def observation(pb, session, info, step):
    """A 40×30 frame per camera with a block moving 2 px per step."""
    w, h = 40, 30
    pixels = bytearray(w * h * 3)
    x0 = (step * 2) % (w - 6)
    for y in range(10, 16):
        for x in range(x0, x0 + 6):
            i = (y * w + x) * 3
            pixels[i : i + 3] = b"\xe0\xc0\x30"
    images = [pb.Image(camera=c, width=w, height=h, raw_rgb=bytes(pixels)) for c in info.cameras]
    return pb.Observation(session_id=session, step=step, images=images, state=[0.1 * step] * info.state_dim)


def open_zenoh(endpoint, mode):
    """An eclipse-zenoh session connected to `endpoint` only (no scouting):
    `mode` "peer" (listening nowhere) or "client"."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    if mode == "peer":
        conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("listen/endpoints", "[]")
    return zenoh.open(conf)
