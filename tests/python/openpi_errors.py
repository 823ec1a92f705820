"""Bad input over the openpi websocket protocol, from a plain `websockets`
client packing with openpi-client's own `msgpack_numpy`.

Each case opens a fresh connection, reads the metadata frame, sends one bad
message and records what came back: openpi's server answers a failure with
one text frame (the error) and then closes with code 1011. The script
asserts that shape of answer for every case and prints one JSON line
`{case: {"text", "close_code", "close_reason"}}` (plus `pipelined` and
`after_errors`) for the Rust test to check the messages.
"""

import argparse
import json
import os
import sys

for _k in list(os.environ):
    if _k.lower().endswith("_proxy"):
        del os.environ[_k]

import numpy as np  # noqa: E402
import websockets.exceptions  # noqa: E402
import websockets.sync.client  # noqa: E402
from openpi_client import msgpack_numpy  # noqa: E402


def good_obs() -> dict:
    img = np.full((224, 224, 3), 128, dtype=np.uint8)
    return {
        "observation/image": img,
        "observation/wrist_image": img,
        "observation/state": np.zeros(8, dtype=np.float64),
        "prompt": "pick up the bowl",
    }


def without(key: str) -> dict:
    obs = good_obs()
    del obs[key]
    return obs


def with_(key: str, value) -> dict:
    obs = good_obs()
    obs[key] = value
    return obs


def cases() -> dict:
    """case name -> the websocket message sent (bytes: binary, str: text)."""
    nan_state = np.zeros(8)
    nan_state[2] = np.nan
    pack = msgpack_numpy.packb
    return {
        "malformed_msgpack": b"\xc1 this is not msgpack",
        "truncated_msgpack": pack(good_obs())[:1000],
        "not_a_map": pack([1, 2, 3]),
        "text_frame": "observation/image please",
        "image_2d": pack(with_("observation/image", np.zeros((224, 224), dtype=np.uint8))),
        "image_int64": pack(with_("observation/image", np.zeros((224, 224, 3), dtype=np.int64))),
        "image_not_array": pack(with_("observation/image", [1, 2, 3])),
        "no_images": pack({"observation/state": np.zeros(8), "prompt": "x"}),
        "missing_state": pack(without("observation/state")),
        "state_length": pack(with_("observation/state", np.zeros(5))),
        "state_nan": pack(with_("observation/state", nan_state)),
        "prompt_not_str": pack(with_("prompt", 17)),
        "camera_dropped": [pack(good_obs()), pack(without("observation/wrist_image"))],
        "camera_added": [pack(without("observation/wrist_image")), pack(good_obs())],
    }


def connect(url):
    ws = websockets.sync.client.connect(url, compression=None, max_size=None, open_timeout=10)
    meta = msgpack_numpy.unpackb(ws.recv(timeout=10))
    assert isinstance(meta, dict) and meta.get("server") == "fibvla", meta
    return ws


def failure(url, message) -> dict:
    """`message`, or a list whose last message is the bad one (the others
    must be answered with actions)."""
    ws = connect(url)
    *before, message = message if isinstance(message, list) else [message]
    for m in before:
        ws.send(m)
        reply = ws.recv(timeout=60)
        assert isinstance(reply, bytes), f"a good observation got {reply!r}"
    ws.send(message)
    text = ws.recv(timeout=30)
    assert isinstance(text, str), f"expected a text error frame, got {type(text)}"
    try:
        extra = ws.recv(timeout=10)
        raise AssertionError(f"the connection stayed open after the error: {extra!r}")
    except websockets.exceptions.ConnectionClosed as e:
        rcvd = e.rcvd
    assert rcvd is not None, "no close frame received"
    return {"text": text, "close_code": rcvd.code, "close_reason": rcvd.reason}


def pipelined(url) -> dict:
    """Two observations without waiting: answered in order, one each."""
    ws = connect(url)
    ws.send(msgpack_numpy.packb(good_obs()))
    ws.send(msgpack_numpy.packb(good_obs()))
    shapes = []
    for _ in range(2):
        reply = msgpack_numpy.unpackb(ws.recv(timeout=60))
        shapes.append(list(reply["actions"].shape))
    ws.close()
    return {"shapes": shapes}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--url", required=True)
    args = p.parse_args()
    out = {name: failure(args.url, msg) for name, msg in cases().items()}
    out["pipelined"] = pipelined(args.url)
    # The server keeps serving after all of that.
    ws = connect(args.url)
    ws.send(msgpack_numpy.packb(good_obs()))
    reply = msgpack_numpy.unpackb(ws.recv(timeout=60))
    ws.close()
    out["after_errors"] = {"shape": list(reply["actions"].shape), "dtype": str(reply["actions"].dtype)}
    print(json.dumps(out))


if __name__ == "__main__":
    sys.exit(main())
