"""An independent Zenoh client of a fleet whose replica drains with handoff:
Python eclipse-zenoh, protobuf classes generated from our .proto. Opens a
session on --replica through the documented placement (`<session>/open?
replica=<name>`, then the holder token), streams an episode paced, and when
an ErrorReply names `moved_to` follows the session: once the new holder's
token is seen, the observations from `moved_step` on are sent again with
`resent` set. Prints one JSON line with the chunks' steps and the moves."""

import argparse
import json
import queue
import sys
import threading
import time

import zenoh
from peer_common import compile_proto, observation, open_zenoh


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--server", required=True, help="a Zenoh router's endpoint")
    ap.add_argument("--prefix", default="fibvla")
    ap.add_argument("--session", default="py-handoff")
    ap.add_argument("--replica", required=True)
    ap.add_argument("--steps", type=int, default=24)
    ap.add_argument("--pace", type=float, default=0.05)
    ap.add_argument("--ready-file", required=True)
    ap.add_argument("--timeout", type=float, default=60.0)
    args = ap.parse_args()
    pb = compile_proto(grpc=False)

    z = open_zenoh(args.server, "client")
    base = f"{args.prefix}/{args.session}"
    chunks, errors = queue.Queue(), queue.Queue()
    holders, changed = set(), threading.Condition()

    def on_holder(s):
        name = str(s.key_expr).rsplit("/", 1)[-1]
        with changed:
            if s.kind == zenoh.SampleKind.PUT:
                holders.add(name)
            else:
                holders.discard(name)
            changed.notify_all()

    def wait_holder(name):
        with changed:
            if not changed.wait_for(lambda: name in holders, timeout=args.timeout):
                sys.exit(f"replica {name} never held {args.session}")

    subs = [
        z.declare_subscriber(f"{base}/actions", lambda s: chunks.put(s.payload.to_bytes())),
        z.declare_subscriber(f"{base}/error", lambda s: errors.put(s.payload.to_bytes())),
        z.liveliness().declare_subscriber(f"{base}/holder/*", on_holder, history=True),
    ]
    opened = None
    for r in z.get(f"{base}/open?replica={args.replica}", timeout=args.timeout,
                   payload=pb.OpenSessionRequest(instruction="python peer").SerializeToString()):
        if r.ok is None:
            sys.exit(f"open refused: {pb.ErrorReply.FromString(r.err.payload.to_bytes())}")
        opened = pb.OpenSessionResponse.FromString(r.ok.payload.to_bytes())
    if opened is None:
        sys.exit(f"no replica answered the open on {args.replica}")
    info = opened.info
    wait_holder(args.replica)
    # Tells the test the session is open: it drains the replica meanwhile.
    open(args.ready_file, "w").close()

    def send(obs):
        z.put(f"{base}/obs", obs.SerializeToString(),
              congestion_control=zenoh.CongestionControl.BLOCK)

    sent, steps, moves, due = [], [], [], 0
    for t in range(args.steps):
        obs = observation(pb, args.session, info, t)
        send(obs)
        sent.append(obs)
        deadline = time.monotonic() + args.timeout
        while t >= due:
            if time.monotonic() > deadline:
                sys.exit(f"no chunk for step {t} within {args.timeout} s (moves: {moves})")
            try:
                c = pb.ActionChunk.FromString(chunks.get(timeout=0.05))
                steps.append(c.start_step)
                due = max(c.next_step, c.start_step + 1)
                sent = [o for o in sent if o.step > c.start_step]
                continue
            except queue.Empty:
                pass
            try:
                e = pb.ErrorReply.FromString(errors.get_nowait())
            except queue.Empty:
                continue
            if not e.HasField("moved_to"):
                sys.exit(f"error at step {t}: {e.code}: {e.message}")
            if moves and moves[-1]["replica"] == e.moved_to:
                continue  # a late copy of the notice already followed
            if len(moves) >= 3:
                sys.exit(f"moved too often: {moves}")
            moves.append({"next_step": e.moved_step, "replica": e.moved_to})
            wait_holder(e.moved_to)
            sent = [o for o in sent if o.step >= e.moved_step]
            for o in sent:
                o.resent = True
                send(o)
        time.sleep(args.pace)
    for r in z.get(f"{base}/close", timeout=args.timeout):
        pass
    for s in subs:
        s.undeclare()
    z.close()
    print(json.dumps({"replica": args.replica, "chunk_steps": steps, "moves": moves}))


if __name__ == "__main__":
    main()
