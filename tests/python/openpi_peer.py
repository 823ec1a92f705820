"""An independent openpi peer: the unmodified openpi-client
`WebsocketClientPolicy` (the class openpi's LIBERO and ALOHA examples use)
talking to `fibvla serve`.

Modes (each prints ONE JSON line on stdout for the Rust test to check):

* `episode`: one connection, LIBERO-style observations (uint8 HWC images,
  float64 state, prompt; or with `--layout aloha` ALOHA-style: nested
  uint8 CHW images, no prompt) for `--steps` requests. Asserts what openpi's own
  clients rely on (metadata dict, `actions` float ndarray [H, D], timings)
  and prints the actions, timings and round trips. With `--dump DIR` it
  also writes every observation's raw image bytes and state there, so the
  Rust side can feed the very same inputs to the engine and compare.
* `concurrent`: episode A alone, then A again while B (different images,
  state and prompt) runs on a second connection in lock step. Asserts
  that A's actions did not change (B's history must not leak into A).
* `auth`: with `--api-key`, a client without a key and one with a wrong
  key are refused with HTTP 401, the right key is served.
"""

import argparse
import json
import os
import pathlib
import sys
import threading
import time

# websockets >= 15 routes connections through *_proxy settings; the server
# is on loopback.
for _k in list(os.environ):
    if _k.lower().endswith("_proxy"):
        del os.environ[_k]

import numpy as np  # noqa: E402
import websockets.exceptions  # noqa: E402
from openpi_client import websocket_client_policy as wcp  # noqa: E402

H = W = 224
# What openpi's example clients send: LIBERO (flat keys, HWC images, a
# prompt) and ALOHA (nested "images" of CHW images, "state", no prompt).
LAYOUTS = {
    "libero": {"cameras": ["observation/image", "observation/wrist_image"], "state": "observation/state", "state_dim": 8},
    "aloha": {"cameras": ["images/cam_high", "images/cam_left_wrist"], "state": "state", "state_dim": 14},
}
METADATA_KEYS = ("server", "session_id", "cameras", "state_dim", "action_dim", "action_horizon", "steps_per_request")


def frame(cam: int, step: int, variant: int) -> np.ndarray:
    """A gradient with a square that moves every step (so the history
    encoding sees motion); `variant` changes everything."""
    y, x = np.mgrid[0:H, 0:W]
    base = (3 * x + 2 * y + 40 * cam + 97 * variant) % 256
    img = np.stack([base, base[::-1], 255 - base], axis=-1).astype(np.uint8)
    x0 = (9 * step + 30 * cam + 50 * variant) % (W - 40)
    img[60:100, x0 : x0 + 40] = (230, 190, 40)
    return img


def state_of(step: int, variant: int, dim: int) -> np.ndarray:
    return np.array([0.25 * (i - 3) + 0.125 * step + variant for i in range(dim)], dtype=np.float64)


def observation(step: int, variant: int, prompt: str, layout: str = "libero") -> tuple:
    """The observation, and each camera's image as HWC (what was meant)."""
    spec = LAYOUTS[layout]
    images = [frame(c, step, variant) for c in range(len(spec["cameras"]))]
    obs = {}
    for key, img in zip(spec["cameras"], images):
        if layout == "aloha":
            obs.setdefault("images", {})[key.split("/")[1]] = np.ascontiguousarray(img.transpose(2, 0, 1))
        else:
            obs[key] = img
    obs[spec["state"]] = state_of(step, variant, spec["state_dim"])
    if prompt:
        obs["prompt"] = prompt
    return obs, images


def connect(url: str, api_key=None) -> wcp.WebsocketClientPolicy:
    # A `host` starting with "ws" is used verbatim by the client.
    return wcp.WebsocketClientPolicy(url, api_key=api_key)


def check_metadata(meta) -> None:
    assert isinstance(meta, dict), f"metadata is {type(meta)}"
    missing = [k for k in METADATA_KEYS if k not in meta]
    assert not missing, f"metadata lacks {missing}: {meta}"
    assert meta["server"] == "fibvla", meta


def check_reply(reply, meta, index: int) -> np.ndarray:
    actions = reply["actions"]
    assert isinstance(actions, np.ndarray), f"actions is {type(actions)}"
    assert actions.dtype == np.float32, actions.dtype
    assert actions.shape == (meta["action_horizon"], meta["action_dim"]), actions.shape
    assert np.isfinite(actions).all(), "non-finite actions"
    st = reply["server_timing"]
    assert isinstance(st["infer_ms"], float) and st["infer_ms"] > 0, st
    # As openpi's server: no previous round trip on a connection's first reply.
    assert ("prev_total_ms" in st) == (index > 0), st
    assert reply["policy_timing"]["infer_ms"] > 0, reply["policy_timing"]
    # What the LIBERO example does with a reply.
    plan = actions[: meta["steps_per_request"]].tolist()
    assert len(plan) == meta["steps_per_request"] and len(plan[0]) == meta["action_dim"]
    return actions


def run_episode(policy, steps: int, variant: int, prompt: str, dump=None, barrier=None, layout="libero") -> dict:
    meta = policy.get_server_metadata()
    check_metadata(meta)
    actions, timings, rtts = [], [], []
    for i in range(steps):
        obs, images = observation(i, variant, prompt, layout)
        if dump is not None:
            for c, img in enumerate(images):
                (dump / f"{i}_{c}.rgb").write_bytes(img.tobytes())
            (dump / f"{i}_state.json").write_text(json.dumps(obs[LAYOUTS[layout]["state"]].tolist()))
        if barrier is not None:
            barrier.wait(timeout=60)
        t0 = time.perf_counter()
        reply = policy.infer(obs)
        rtts.append((time.perf_counter() - t0) * 1e3)
        actions.append(check_reply(reply, meta, i))
        timings.append(reply["server_timing"])
    return {"metadata": meta, "actions": actions, "server_timing": timings, "round_trip_ms": rtts}


def summary(rtts) -> dict:
    r = sorted(rtts)
    return {"median": r[len(r) // 2], "max": r[-1], "n": len(r)}


def episode(args) -> dict:
    dump = pathlib.Path(args.dump) if args.dump else None
    if dump:
        dump.mkdir(parents=True, exist_ok=True)
    policy = connect(args.url)
    out = run_episode(policy, args.steps, 0, args.prompt, dump, layout=args.layout)
    out["actions"] = [a.tolist() for a in out["actions"]]
    out["round_trip"] = summary(out.pop("round_trip_ms"))
    return out


def max_diff(a, b) -> float:
    return max(float(np.abs(x - y).max()) for x, y in zip(a, b))


def concurrent(args) -> dict:
    alone = run_episode(connect(args.url), args.steps, 0, "task a")
    a2, b = connect(args.url), connect(args.url)
    barrier = threading.Barrier(2)
    results, errors = {}, []

    def run(name, policy, variant, prompt):
        try:
            results[name] = run_episode(policy, args.steps, variant, prompt, barrier=barrier)
        except Exception as e:  # reported below, with the other thread's
            errors.append(f"{name}: {e!r}")
            barrier.abort()

    threads = [
        threading.Thread(target=run, args=("a", a2, 0, "task a")),
        threading.Thread(target=run, args=("b", b, 1, "task b")),
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    together, other = results["a"], results["b"]
    ids = [r["metadata"]["session_id"] for r in (alone, together, other)]
    assert len(set(ids)) == 3, f"connections share a session id: {ids}"
    # Batching may change the last bits; the history must not leak.
    d_same = max_diff(alone["actions"], together["actions"])
    d_other = max_diff(alone["actions"], other["actions"])
    assert d_same < 1e-4, f"A's actions changed by {d_same} while B ran"
    assert d_other > 1e-3, f"B's different inputs gave A's actions (diff {d_other})"
    return {
        "session_ids": ids,
        "steps_per_request": together["metadata"]["steps_per_request"],
        "a_alone_vs_together": d_same,
        "a_vs_b": d_other,
        "round_trip": summary(together["round_trip_ms"] + other["round_trip_ms"]),
    }


def refused_status(url, api_key):
    try:
        connect(url, api_key)
    except websockets.exceptions.InvalidStatus as e:
        return e.response.status_code
    return None


def auth(args) -> dict:
    out = {"no_key": refused_status(args.url, None), "wrong_key": refused_status(args.url, args.api_key + "x")}
    assert out["no_key"] == 401 and out["wrong_key"] == 401, out
    served = run_episode(connect(args.url, args.api_key), 1, 0, "authorised")
    out["with_key_actions_shape"] = list(served["actions"][0].shape)
    return out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("mode", choices=["episode", "concurrent", "auth"])
    p.add_argument("--url", required=True, help="ws://HOST:PORT")
    p.add_argument("--steps", type=int, default=5)
    p.add_argument("--prompt", default="put the bowl on the plate", help='"" sends none')
    p.add_argument("--layout", choices=sorted(LAYOUTS), default="libero", help="episode mode")
    p.add_argument("--dump", help="directory for the observations sent (episode mode)")
    p.add_argument("--api-key", default="")
    args = p.parse_args()
    out = {"episode": episode, "concurrent": concurrent, "auth": auth}[args.mode](args)
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
