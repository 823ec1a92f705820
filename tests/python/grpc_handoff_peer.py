"""An independent gRPC client of a fleet whose replica drains with handoff:
Python grpcio, stubs generated from our .proto. Opens sessions through the
balancer until one lands on --replica (closing the others), streams an
episode paced, and when the stream ends UNAVAILABLE with the trailing
`x-fibvla-moved-step` follows the session: a new stream through the
balancer, the observations sent again from that step. Prints one JSON
line with the chunks' steps and the moves it followed."""

import argparse
import json
import time

import grpc
from peer_common import compile_proto, observation


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True)
    ap.add_argument("--replica", required=True)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--pace", type=float, default=0.05)
    ap.add_argument("--ready-file", required=True)
    args = ap.parse_args()
    pb, pb_grpc = compile_proto(grpc=True)
    channel = grpc.insecure_channel(args.server)
    grpc.channel_ready_future(channel).result(timeout=30)
    stub = pb_grpc.PolicyStub(channel)

    session, info, replica = None, None, None
    for _ in range(6):
        opened, call = stub.OpenSession.with_call(
            pb.OpenSessionRequest(instruction="python peer", every_chunk=True), timeout=30)
        on = dict(call.initial_metadata()).get("x-fibvla-replica", "")
        if on == args.replica and session is None:
            session, info, replica = opened.session_id, opened.info, on
        else:
            stub.CloseSession(pb.CloseSessionRequest(session_id=opened.session_id), timeout=10,
                              metadata=(("x-fibvla-session", opened.session_id),))
    assert session is not None, f"no session landed on {args.replica}"
    sticky = (("x-fibvla-session", session),)
    # Tells the test the session is open: it drains the replica meanwhile.
    open(args.ready_file, "w").close()

    def paced(start):
        for t in range(start, args.steps):
            yield observation(pb, session, info, t)
            time.sleep(args.pace)

    steps, moves, start = [], [], 0
    while True:
        try:
            for c in stub.Stream(paced(start), timeout=120, metadata=sticky):
                steps.append(c.start_step)
            break
        except grpc.RpcError as e:
            trailers = dict(e.trailing_metadata() or ())
            moved = trailers.get("x-fibvla-moved-step")
            if e.code() != grpc.StatusCode.UNAVAILABLE or moved is None or len(moves) >= 3:
                raise
            start = int(moved)
            moves.append({"next_step": start, "replica": trailers.get("x-fibvla-replica", "")})
    stub.CloseSession(pb.CloseSessionRequest(session_id=session), timeout=10, metadata=sticky)
    print(json.dumps({"replica": replica, "chunk_steps": steps, "moves": moves}))


if __name__ == "__main__":
    main()
