#!/usr/bin/env python3
"""A toy "simulator" driven by a FibVLA server over Zenoh (no simulator dependency).

A 2-D point moves toward the commanded action (its first two values: a target in [-1, 1]^2, at
most 0.1 per step); it is drawn into a small
image with numpy. The example opens a session, publishes a fibvla.v1.Observation every control
step on <prefix>/<session>/obs, executes the fibvla.v1.ActionChunk messages the server publishes
on <prefix>/<session>/actions (action at step s = chunk.actions[s - chunk.start_step]) and
prints one JSON summary. Exit status 1 if the server reported an error or a chunk never came.

    python client/python/zenoh_sim.py --server tcp/127.0.0.1:7447 --steps 40
"""
import argparse, json, queue, secrets, sys, time

import numpy as np
import zenoh

from fibvla_proto import policy_pb2 as pb

ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
ap.add_argument("--server", default="tcp/127.0.0.1:7447", help="the server's Zenoh endpoint")
ap.add_argument("--prefix", default="fibvla")
ap.add_argument("--session", default=f"sim-{secrets.token_hex(4)}", help="session name (default: random)")
ap.add_argument("--steps", type=int, default=40, help="control steps to run")
ap.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for a query reply or a due chunk")
ap.add_argument("--zenoh-mode", default="client", choices=["client", "peer"])
ap.add_argument("--prompt", default="move the dot to the green target")
args = ap.parse_args()

conf = zenoh.Config()
conf.insert_json5("mode", json.dumps(args.zenoh_mode))
conf.insert_json5("connect/endpoints", json.dumps([args.server]))
conf.insert_json5("scouting/multicast/enabled", "false")
try:
    z = zenoh.open(conf)
except zenoh.ZError as e:
    print(json.dumps({"session": args.session, "steps": 0, "chunks_received": 0, "errors": [f"cannot reach {args.server}: {e}"]}))
    sys.exit(1)
base = f"{args.prefix}/{args.session}"
inbox = queue.Queue()  # ("chunk" | "error", bytes), filled by Zenoh's callback threads
subs = [z.declare_subscriber(f"{base}/actions", lambda s: inbox.put(("chunk", s.payload.to_bytes()))),
        z.declare_subscriber(f"{base}/error", lambda s: inbox.put(("error", s.payload.to_bytes())))]
pub = z.declare_publisher(f"{base}/obs", congestion_control=zenoh.CongestionControl.BLOCK)


def query(key, payload=None):
    kw = {"payload": payload} if payload is not None else {}
    for r in z.get(key, timeout=args.timeout, **kw):
        if r.ok is not None:
            return r.ok.payload.to_bytes()
        raise RuntimeError(f"{key}: {pb.ErrorReply.FromString(r.err.payload.to_bytes())}")
    raise RuntimeError(f"no reply on {key} (is the FibVLA server running at {args.server}?)")


summary = {"session": args.session, "steps": 0, "chunks_received": 0, "observations_sent": 0, "errors": []}
try:
    info = pb.PolicyInfo.FromString(query(f"{args.prefix}/info"))
    cam, w, h = (info.cameras[0] if info.cameras else "image"), info.image_width or 224, info.image_height or 224
    opened = pb.OpenSessionResponse.FromString(query(f"{base}/open", pb.OpenSessionRequest(
        instruction=args.prompt, cameras=[cam], seed=0).SerializeToString()))
    info = opened.info if opened.HasField("info") else info
    pos, target = np.array([-0.6, -0.6]), np.array([0.5, 0.4])
    yy, xx = np.mgrid[0:h, 0:w]
    chunks, t0 = [], time.perf_counter()

    def render():
        img = np.full((h, w, 3), 235, np.uint8)
        for p, color, r in ((target, (40, 180, 60), 0.06), (pos, (220, 40, 40), 0.05)):
            cx, cy = (p[0] + 1) / 2 * (w - 1), (1 - (p[1] + 1) / 2) * (h - 1)
            img[(xx - cx) ** 2 + (yy - cy) ** 2 <= (r * w) ** 2] = color
        return img

    for step in range(args.steps):
        obs = pb.Observation(session_id=args.session, step=step, state=[*pos, *[0.0] * max(0, info.state_dim - 2)])
        obs.images.add(camera=cam, width=w, height=h, raw_rgb=render().tobytes())
        if step == 0:
            obs.prompt = args.prompt
        pub.put(obs.SerializeToString())
        summary["observations_sent"] += 1
        deadline = time.monotonic() + args.timeout
        while True:  # the newest chunk that covers this step, else wait for it
            live = [c for c in chunks if c.start_step <= step < c.start_step + c.horizon]
            fresh = [c for c in live if step < (c.next_step or c.start_step + c.execute_steps)]
            if fresh:
                break
            try:
                kind, raw = inbox.get(timeout=max(0.0, deadline - time.monotonic()))
            except queue.Empty:
                raise RuntimeError(f"no ActionChunk for step {step} within {args.timeout} s") from None
            if kind == "error":
                raise RuntimeError(f"server error: {pb.ErrorReply.FromString(raw)}")
            chunks.append(pb.ActionChunk.FromString(raw))
            summary["chunks_received"] += 1
        c = fresh[-1]
        i = step - c.start_step
        action = np.array(c.actions[i * c.action_dim:(i + 1) * c.action_dim])
        step_to = np.clip(action[:2], -1, 1) - pos  # the action is a target; move toward it, 0.1 per step at most
        pos = pos + step_to * min(1.0, 0.1 / max(float(np.linalg.norm(step_to)), 1e-9))
        summary["steps"] = step + 1
        chunks = live
    summary["control_loop_hz"] = round(summary["steps"] / (time.perf_counter() - t0), 2)
    summary["final_position"] = [round(float(v), 4) for v in pos]
    query(f"{base}/close")
except (RuntimeError, zenoh.ZError) as e:
    summary["errors"].append(str(e).replace("\n", " "))
finally:
    for s in subs:
        s.undeclare()
    z.close()
print(json.dumps(summary))
sys.exit(1 if summary["errors"] else 0)
