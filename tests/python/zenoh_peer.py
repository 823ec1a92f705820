"""An independent Zenoh peer: Python eclipse-zenoh with protobuf classes
generated here from our .proto (nothing of the project's own code). Queries
info, opens a session, streams an episode on <prefix>/<session>/obs and
collects the chunks published on .../actions, sends two bad observations
(expects ErrorReply on .../error), infers on an unknown session, closes, and
prints one JSON line with what it saw."""

import argparse
import json
import queue
import sys
import time

import zenoh
from peer_common import compile_proto, observation, open_zenoh


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True, help="the server's Zenoh endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--prefix", default="fibvla")
    ap.add_argument("--session", default="py-peer")
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    pb = compile_proto(grpc=False)

    z = open_zenoh(args.server, "peer")
    base = f"{args.prefix}/{args.session}"
    chunks, errors = queue.Queue(), queue.Queue()
    subs = [
        z.declare_subscriber(f"{base}/actions", lambda s: chunks.put((time.perf_counter(), str(s.encoding), s.payload.to_bytes()))),
        z.declare_subscriber(f"{base}/error", lambda s: errors.put(s.payload.to_bytes())),
    ]

    def query(key, payload=None):
        kw = {"payload": payload} if payload is not None else {}
        for r in z.get(key, timeout=args.timeout, **kw):
            if r.ok is not None:
                return True, r.ok.payload.to_bytes()
            return False, pb.ErrorReply.FromString(r.err.payload.to_bytes())
        sys.exit(f"no reply on {key}")

    ok, raw = query(f"{args.prefix}/info")
    assert ok, raw
    info = pb.PolicyInfo.FromString(raw)
    ok, raw = query(f"{base}/open", pb.OpenSessionRequest(instruction="python peer", seed=7).SerializeToString())
    assert ok, raw
    opened = pb.OpenSessionResponse.FromString(raw)
    assert opened.session_id == args.session, opened
    info = opened.info
    L = info.execute_steps

    pub = z.declare_publisher(f"{base}/obs", encoding=zenoh.Encoding("application/protobuf;fibvla.v1.Observation"),
                              congestion_control=zenoh.CongestionControl.BLOCK)
    # Closed loop: publish every step; at aligned steps wait for the chunk.
    steps, latency, first_actions, encoding = [], [], None, None
    for t in range(args.steps):
        sent = time.perf_counter()
        pub.put(observation(pb, args.session, info, t).SerializeToString())
        if t % L:
            continue
        try:
            got, encoding, raw = chunks.get(timeout=args.timeout)
        except queue.Empty:
            sys.exit(f"no chunk for step {t} within {args.timeout} s")
        c = pb.ActionChunk.FromString(raw)
        assert len(c.actions) == c.horizon * c.action_dim, "chunk shape"
        latency.append(round((got - sent) * 1e3, 3))
        steps.append(c.start_step)
        if first_actions is None:
            first_actions = list(c.actions)
    time.sleep(0.3)
    while not chunks.empty():  # strays: a chunk at a step that is not due
        steps.append(pb.ActionChunk.FromString(chunks.get()[2]).start_step)

    def refused(payload):
        pub.put(payload)
        e = pb.ErrorReply.FromString(errors.get(timeout=args.timeout))
        return e.code, e.message

    bad_code, bad_message = refused(b"\xff\xff\xff\x01")
    nan = observation(pb, args.session, info, args.steps)
    nan.state[0] = float("nan")
    nan_code, nan_message = refused(nan.SerializeToString())
    ok, e = query(f"{args.prefix}/nobody/infer", observation(pb, "nobody", info, 0).SerializeToString())
    unknown_code = "ok" if ok else e.code
    closed, _ = query(f"{base}/close")
    for s in subs:
        s.undeclare()
    z.close()
    print(json.dumps({
        "info": {"execute_steps": info.execute_steps, "cameras": list(info.cameras), "chunk_length": info.chunk_length},
        "chunk_steps": steps, "chunk_encoding": encoding, "latency_ms": latency, "first_actions": first_actions,
        "bad_code": bad_code, "bad_message": bad_message, "nan_code": nan_code, "nan_message": nan_message,
        "unknown_code": unknown_code, "closed": closed,
    }))


if __name__ == "__main__":
    main()
