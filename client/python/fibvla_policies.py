"""Policy clients for the simulator loops (libero_eval.py, mikasa_eval.py).

Every client has the same interface, so one environment loop serves them all:

    policy.start_episode(instruction)   # before the first control step of an episode
    action = policy.act(step, frame)    # once per control step (step = 0, 1, 2, ...)
    policy.end_episode(success)
    policy.close()

and exposes ``session_id`` (for the server's HTTP API), ``new_chunk`` (True when
the action ``act`` just returned came from a chunk that arrived at this step)
and ``stats`` (requests, actions received, server latencies).

Clients:
    OpenpiPolicy  the unmodified openpi_client.WebsocketClientPolicy (openpi's
                  LIBERO example semantics: infer when the plan is empty, execute
                  replan_steps actions of each chunk).
    ZenohPolicy   streams every control step as a protobuf fibvla.v1.Observation
                  over Zenoh; the server keeps the history and publishes
                  fibvla.v1.ActionChunk messages when a chunk is due.
    LocalPolicy   no server: zero or random actions in chunks (debugging the env loop).
"""

from __future__ import annotations

import collections
import dataclasses
import io
import json
import logging
import os
import queue
import secrets
import sys
import time
import urllib.error
import urllib.request

import numpy as np

log = logging.getLogger("fibvla")


@dataclasses.dataclass
class Frame:
    """One control step's observation, already in the model's conventions."""

    images: dict  # camera name ("image", "wrist_image") -> uint8 HWC array (224x224x3)
    state: np.ndarray  # proprioceptive state, unnormalised
    prompt: str  # task instruction


@dataclasses.dataclass
class Stats:
    requests: int = 0  # openpi: infer calls; zenoh: chunks received (one per scheduled request)
    actions_received: int = 0  # action rows received from the server (sum of chunk horizons)
    observations_sent: int = 0
    latencies_ms: list = dataclasses.field(default_factory=list)  # server-reported per request
    round_trip_ms: list = dataclasses.field(default_factory=list)  # client-measured wait per request


class ServerError(RuntimeError):
    """The server reported an error (openpi text frame or fibvla.v1.ErrorReply)."""


def percentiles(values) -> dict:
    if not values:
        return {"p50": None, "p90": None, "p99": None}
    a = np.asarray(values, dtype=np.float64)
    return {k: round(float(np.percentile(a, q)), 3) for k, q in (("p50", 50), ("p90", 90), ("p99", 99))}


def fit_action(action: np.ndarray, action_dim: int, warned: list) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64).reshape(-1)
    if a.shape[0] < action_dim:
        raise ServerError(f"server sent {a.shape[0]}-d actions, the environment needs {action_dim}")
    if a.shape[0] > action_dim:
        if not warned:
            log.warning("server sent %d-d actions; using the first %d", a.shape[0], action_dim)
            warned.append(True)
        a = a[:action_dim]
    return a


# --------------------------------------------------------------------------- openpi


class OpenpiPolicy:
    """openpi websocket protocol through the unmodified openpi_client.

    camera_keys maps our camera names to openpi observation keys (LIBERO preset
    by default). By default it reconnects for every episode, so each episode is
    a fresh server session (fresh history); ``single_connection=True`` keeps one
    connection for the whole run, as openpi's example does.
    """

    name = "openpi"

    def __init__(self, server: str, action_dim: int = 7, replan_steps: int | None = None,
                 camera_keys: dict | None = None, state_key: str = "observation/state",
                 prompt_key: str = "prompt", single_connection: bool = False):
        from openpi_client import websocket_client_policy  # noqa: F401  (fail early if missing)

        self.server = server if server.startswith("ws") else f"ws://{server}"
        self.action_dim = action_dim
        self._replan_override = replan_steps
        self.camera_keys = camera_keys or {"image": "observation/image", "wrist_image": "observation/wrist_image"}
        self.state_key, self.prompt_key = state_key, prompt_key
        self.single_connection = single_connection
        self.stats = Stats()
        self.client = None
        self.metadata: dict = {}
        self.session_id = None
        self.new_chunk = False
        self.replan_steps = replan_steps or 5
        self._plan: collections.deque = collections.deque()
        self._warned: list = []

    def _connect(self):
        from openpi_client import websocket_client_policy

        self._disconnect()
        log.info("connecting to %s", self.server)
        self.client = websocket_client_policy.WebsocketClientPolicy(host=self.server)
        self.metadata = self.client.get_server_metadata() or {}
        self.session_id = self.metadata.get("session_id")
        self.replan_steps = int(self._replan_override or self.metadata.get("execute_steps") or 5)
        log.info("server metadata: %s", {k: v for k, v in self.metadata.items() if not isinstance(v, (bytes, np.ndarray))})

    def _disconnect(self):
        ws = getattr(self.client, "_ws", None)  # WebsocketClientPolicy has no close(); close its socket
        if ws is not None:
            try:
                ws.close()
            except Exception:  # noqa: BLE001 - best effort
                pass
        self.client = None

    def start_episode(self, instruction: str):
        if self.client is None or not self.single_connection:
            self._connect()
        self.client.reset()  # a no-op in openpi_client; kept for parity with openpi
        self._plan.clear()

    def act(self, step: int, frame: Frame) -> np.ndarray:
        self.new_chunk = False
        if not self._plan:
            element = {self.camera_keys[c]: img for c, img in frame.images.items() if c in self.camera_keys}
            element[self.state_key] = np.asarray(frame.state, dtype=np.float64)
            element[self.prompt_key] = str(frame.prompt)
            t = time.perf_counter()
            result = self.client.infer(element)
            self.stats.round_trip_ms.append((time.perf_counter() - t) * 1e3)
            self.stats.requests += 1
            self.stats.observations_sent += 1
            actions = np.asarray(result["actions"])
            if actions.ndim == 1:
                actions = actions[None]
            self.stats.actions_received += int(actions.shape[0])
            timing = result.get("server_timing") or result.get("policy_timing") or {}
            if "infer_ms" in timing:
                self.stats.latencies_ms.append(float(timing["infer_ms"]))
            if len(actions) < self.replan_steps:
                raise ServerError(f"we replan every {self.replan_steps} steps, but the server sent {len(actions)} actions")
            self._plan.extend(actions[: self.replan_steps])
            self.new_chunk = True
        return fit_action(self._plan.popleft(), self.action_dim, self._warned)

    def end_episode(self, success: bool):
        pass

    def close(self):
        self._disconnect()


# --------------------------------------------------------------------------- zenoh


def zenoh_config(endpoint: str, mode: str = "client"):
    import zenoh

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    if mode == "peer":
        c.insert_json5("scouting/gossip/enabled", "false")
        c.insert_json5("listen/endpoints", "[]")
    return c


def new_session_name(kind: str) -> str:
    return f"{kind}-{secrets.token_hex(4)}"


class ZenohPolicy:
    """Streams every control step to the server over Zenoh (key layout in docs/simulators.md).

    <prefix>/<session>/obs      client -> server, fibvla.v1.Observation, every control step
    <prefix>/<session>/actions  server -> client, fibvla.v1.ActionChunk, when a chunk is due
    <prefix>/<session>/error    server -> client, fibvla.v1.ErrorReply
    queryables <prefix>/info, <prefix>/<session>/{open,infer,reset,close}

    A new session (fresh random name) is opened explicitly for each new
    instruction; between episodes of the same instruction the session is reset.
    """

    name = "zenoh"

    def __init__(self, server: str = "tcp/127.0.0.1:7447", prefix: str = "fibvla", action_dim: int = 7,
                 cameras=("image", "wrist_image"), session_name: str | None = None, seed: int | None = None,
                 execute_steps: int | None = None, mode: str = "client", chunk_timeout_s: float = 120.0,
                 query_timeout_s: float = 30.0):
        import zenoh

        from fibvla_proto import policy_pb2

        self.pb = policy_pb2
        self.zenoh = zenoh
        self.prefix = prefix.strip("/")
        self.action_dim = action_dim
        self.cameras = list(cameras)
        self.base_name = session_name or new_session_name("eval")
        self.seed, self.execute_steps_override = seed, execute_steps
        self.chunk_timeout_s, self.query_timeout_s = chunk_timeout_s, query_timeout_s
        self.stats = Stats()
        self.session_id = None
        self.new_chunk = False
        self.info = None
        self._instruction = None
        self._n_sessions = 0
        self._subs = []
        self._pub = None
        self._q: queue.Queue = queue.Queue()
        self._chunks: list = []  # received chunks of the current episode still covering future steps
        self._last_sent = -1
        self._warned: list = []
        self._current = None
        try:
            self.z = zenoh.open(zenoh_config(server, mode))
        except Exception as e:  # noqa: BLE001
            raise ServerError(f"cannot open a Zenoh session to {server} ({mode} mode): {e}") from e
        reply = self._query(f"{self.prefix}/info", None, what="info")
        self.info = policy_pb2.PolicyInfo.FromString(reply)
        log.info("server info: model=%s cameras=%s chunk_length=%d execute_steps=%d", self.info.model,
                 list(self.info.cameras), self.info.chunk_length, self.info.execute_steps)

    # -- zenoh plumbing
    def _query(self, key: str, payload: bytes | None, what: str) -> bytes:
        kwargs = {"timeout": self.query_timeout_s}
        if payload is not None:
            kwargs["payload"] = payload
            kwargs["encoding"] = self.zenoh.Encoding.APPLICATION_PROTOBUF
        for reply in self.z.get(key, **kwargs):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            raise ServerError(f"{what} ({key}) failed: {self._describe_error(reply.err.payload.to_bytes())}")
        raise ServerError(f"no reply to {what} on {key} within {self.query_timeout_s:.0f} s: is the FibVLA server "
                          f"running with Zenoh enabled and prefix '{self.prefix}'?")

    def _describe_error(self, raw: bytes) -> str:
        try:
            e = self.pb.ErrorReply.FromString(raw)
            if e.code or e.message:
                return f"[{e.code}] {e.message} (session {e.session_id or '?'}, step {e.step})"
        except Exception:  # noqa: BLE001 - not an ErrorReply
            pass
        return raw.decode("utf-8", "replace")

    def _on_actions(self, sample):
        self._q.put(("chunk", sample.payload.to_bytes()))

    def _on_error(self, sample):
        self._q.put(("error", sample.payload.to_bytes()))

    def _undeclare(self):
        for s in self._subs:
            try:
                s.undeclare()
            except Exception:  # noqa: BLE001
                pass
        self._subs = []
        if self._pub is not None:
            try:
                self._pub.undeclare()
            except Exception:  # noqa: BLE001
                pass
            self._pub = None

    def _open_session(self, instruction: str):
        self._close_session()
        self._n_sessions += 1
        sid = self.base_name if self._n_sessions == 1 else f"{self.base_name}-{self._n_sessions}"
        base = f"{self.prefix}/{sid}"
        # Subscribe before opening, so the server knows about us before its first chunk.
        self._subs = [self.z.declare_subscriber(f"{base}/actions", self._on_actions),
                      self.z.declare_subscriber(f"{base}/error", self._on_error)]
        self._pub = self.z.declare_publisher(f"{base}/obs", encoding=self.zenoh.Encoding.APPLICATION_PROTOBUF,
                                             congestion_control=self.zenoh.CongestionControl.BLOCK)
        # An evaluation wants a chunk at every due step however slow the
        # model is (results must not depend on the machine's speed), not a
        # robot's newest-wins.
        req = self.pb.OpenSessionRequest(instruction=instruction, cameras=self.cameras, every_chunk=True)
        if self.seed is not None:
            req.seed = int(self.seed)
        if self.execute_steps_override:
            req.execute_steps = int(self.execute_steps_override)
        resp = self.pb.OpenSessionResponse.FromString(self._query(f"{base}/open", req.SerializeToString(), "open"))
        if resp.session_id and resp.session_id != sid:
            log.warning("server named the session %r, we asked for %r; using our key", resp.session_id, sid)
        if resp.HasField("info"):
            self.info = resp.info
        self.session_id = sid
        self._instruction = instruction
        log.info("opened session %s", sid)

    def _close_session(self):
        if self.session_id is not None:
            try:
                self._query(f"{self.prefix}/{self.session_id}/close", None, "close")
            except ServerError as e:
                log.warning("%s", e)
        self._undeclare()
        self.session_id = None

    # -- policy interface
    def start_episode(self, instruction: str):
        if self.session_id is None or instruction != self._instruction:
            self._open_session(instruction)
        else:
            self._query(f"{self.prefix}/{self.session_id}/reset", None, "reset")
        self._chunks, self._last_sent, self._current = [], -1, None
        self._drain(block=False)  # drops chunks left from the previous episode, raises on errors

    def _accept(self, kind: str, raw: bytes):
        if kind == "error":
            raise ServerError(f"server error on {self.prefix}/{self.session_id}/error: {self._describe_error(raw)}")
        c = self.pb.ActionChunk.FromString(raw)
        if c.start_step > self._last_sent:  # a stale chunk from before a reset
            log.debug("dropping chunk for step %d (last observation sent: %d)", c.start_step, self._last_sent)
            return
        if c.horizon == 0 or c.action_dim == 0 or len(c.actions) != c.horizon * c.action_dim:
            raise ServerError(f"malformed ActionChunk: horizon={c.horizon} action_dim={c.action_dim} "
                              f"len(actions)={len(c.actions)}")
        self.stats.requests += 1
        self.stats.actions_received += c.horizon
        if c.HasField("timing"):
            self.stats.latencies_ms.append(c.timing.total_ms)
        self._chunks.append(c)

    def _drain(self, block: bool, timeout: float | None = None):
        try:
            item = self._q.get(timeout=timeout) if block else self._q.get_nowait()
        except queue.Empty:
            return False
        while True:
            if self._last_sent >= 0 or item[0] == "error":
                self._accept(*item)
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return True

    @staticmethod
    def _end(c) -> int:
        end = c.next_step if c.next_step > c.start_step else c.start_step + (c.execute_steps or c.horizon)
        return min(end, c.start_step + c.horizon)

    def _covering(self, step: int):
        self._chunks = [c for c in self._chunks if self._end(c) > step]
        covering = [c for c in self._chunks if c.start_step <= step]
        return covering[-1] if covering else None  # the newest

    def act(self, step: int, frame: Frame) -> np.ndarray:
        obs = self.pb.Observation(session_id=self.session_id, step=int(step),
                                  state=np.asarray(frame.state, dtype=np.float32).tolist())
        for cam, img in frame.images.items():
            img = np.ascontiguousarray(img, dtype=np.uint8)
            obs.images.add(camera=cam, height=img.shape[0], width=img.shape[1], raw_rgb=img.tobytes())
        if step == 0:
            obs.prompt = frame.prompt
        self._pub.put(obs.SerializeToString())
        self.stats.observations_sent += 1
        self._last_sent = step
        self._drain(block=False)
        c = self._covering(step)
        if c is None:
            t = time.perf_counter()
            deadline = t + self.chunk_timeout_s
            while c is None:
                left = deadline - time.perf_counter()
                if left <= 0:
                    raise ServerError(f"no ActionChunk covering step {step} of session {self.session_id} within "
                                      f"{self.chunk_timeout_s:.0f} s (is the server publishing on "
                                      f"{self.prefix}/{self.session_id}/actions?)")
                self._drain(block=True, timeout=min(left, 0.5))
                c = self._covering(step)
            self.stats.round_trip_ms.append((time.perf_counter() - t) * 1e3)
        self.new_chunk = c is not self._current
        self._current = c
        i = step - c.start_step
        row = np.asarray(c.actions[i * c.action_dim:(i + 1) * c.action_dim], dtype=np.float64)
        return fit_action(row, self.action_dim, self._warned)

    def end_episode(self, success: bool):
        pass

    def close(self):
        self._close_session()
        self.z.close()


# --------------------------------------------------------------------------- local stand-in


class LocalPolicy:
    """No server: 'zero' (hold still, gripper open) or 'random' actions, in chunks of execute_steps."""

    def __init__(self, kind: str = "zero", action_dim: int = 7, execute_steps: int = 5, horizon: int = 50,
                 seed: int = 0, gripper_open: float = -1.0):
        self.name, self.action_dim = kind, action_dim
        self.execute_steps, self.horizon = execute_steps, horizon
        self.rng = np.random.default_rng(seed)
        self.gripper_open = gripper_open
        self.stats = Stats()
        self.session_id = None
        self.new_chunk = False
        self._plan: collections.deque = collections.deque()

    def start_episode(self, instruction: str):
        self._plan.clear()

    def act(self, step: int, frame: Frame) -> np.ndarray:
        self.new_chunk = False
        if not self._plan:
            if self.name == "random":
                chunk = self.rng.uniform(-1.0, 1.0, size=(self.horizon, self.action_dim))
            else:
                chunk = np.zeros((self.horizon, self.action_dim))
                chunk[:, -1] = self.gripper_open
            self.stats.requests += 1
            self.stats.actions_received += self.horizon
            self._plan.extend(chunk[: self.execute_steps])
            self.new_chunk = True
        return self._plan.popleft()

    def end_episode(self, success: bool):
        pass

    def close(self):
        pass


# --------------------------------------------------------------------------- video


def fetch_hindsight(http: str, session_id: str, camera: str = "image", timeout: float = 5.0):
    """GET <http>/api/sessions/<session_id>/hindsight.png?camera=<camera> -> uint8 HWC array."""
    from PIL import Image

    url = f"{http.rstrip('/')}/api/sessions/{urllib.request.quote(session_id)}/hindsight.png?camera={camera}"
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return np.asarray(Image.open(io.BytesIO(r.read())).convert("RGB"))


class VideoRecorder:
    """Side by side: the policy's camera views and the server's hindsight image for that step."""

    def __init__(self, path: str, http: str | None, fps: int = 20, camera: str = "image", size: int = 224):
        self.path, self.http, self.fps, self.camera, self.size = path, http, fps, camera, size
        self.frames: list = []
        self._hindsight = None
        self._warned = False

    def _fit(self, img):
        from PIL import Image

        im = Image.fromarray(np.asarray(img, dtype=np.uint8))
        if im.size != (self.size, self.size):
            im = im.resize((self.size, self.size), Image.BILINEAR)
        return np.asarray(im)

    def _placeholder(self, text: str):
        from PIL import Image, ImageDraw

        im = Image.new("RGB", (self.size, self.size), (40, 40, 40))
        ImageDraw.Draw(im).multiline_text((8, 8), text, fill=(200, 200, 200))
        return np.asarray(im)

    def add(self, images: list, session_id: str | None, new_chunk: bool, step: int):
        if self.http and session_id and (new_chunk or self._hindsight is None):
            try:
                self._hindsight = self._fit(fetch_hindsight(self.http, session_id, self.camera))
            except (urllib.error.URLError, OSError, ValueError) as e:
                if not self._warned:
                    log.warning("hindsight image unavailable (%s); the video shows a placeholder", e)
                    self._warned = True
                self._hindsight = self._placeholder("hindsight\nunavailable")
        hind = self._hindsight if self._hindsight is not None else self._placeholder(
            "hindsight\n(no --http)" if not self.http else "hindsight\n(no session)")
        row = np.concatenate([self._fit(i) for i in images] + [hind], axis=1)
        self.frames.append(row)

    def save(self):
        if not self.frames:
            return None
        if self.path.lower().endswith(".gif"):
            from PIL import Image

            ims = [Image.fromarray(f) for f in self.frames]
            ims[0].save(self.path, save_all=True, append_images=ims[1:], duration=int(1000 / self.fps), loop=0)
        else:
            import imageio.v2 as imageio

            imageio.mimwrite(self.path, self.frames, fps=self.fps, macro_block_size=1)
        return self.path


# --------------------------------------------------------------------------- shared CLI bits


def add_policy_args(ap, default_server_openpi: str = "ws://127.0.0.1:8000"):
    ap.add_argument("--mode", choices=["openpi", "zenoh", "zero", "random"], required=True,
                    help="openpi: websocket (openpi_client); zenoh: streaming protobuf; zero/random: no server")
    ap.add_argument("--server", help=f"openpi: ws://HOST:PORT (default {default_server_openpi}); "
                                     "zenoh: endpoint (default tcp/127.0.0.1:7447)")
    ap.add_argument("--prefix", default="fibvla", help="Zenoh key prefix (default fibvla)")
    ap.add_argument("--zenoh-mode", choices=["client", "peer"], default="client",
                    help="Zenoh session mode (multicast scouting is always off)")
    ap.add_argument("--session", help="Zenoh session name (default: a fresh random one per run)")
    ap.add_argument("--replan-steps", type=int, default=None,
                    help="openpi: actions executed per chunk (default: the server's execute_steps, else 5); "
                         "zenoh: requested execute_steps override; zero/random: chunk step (default 5)")
    ap.add_argument("--single-connection", action="store_true",
                    help="openpi: one websocket for the whole run (openpi's example); default: one per episode")
    ap.add_argument("--chunk-timeout", type=float, default=120.0,
                    help="zenoh: seconds to wait for a due chunk before failing (default 120)")
    ap.add_argument("--seed", type=int, default=7, help="env seed (LIBERO default 7 as openpi; MIKASA: 4242424242 + episode) and the server's noise seed")
    ap.add_argument("--json", action="store_true", help="print ONE JSON object with the results on stdout")
    ap.add_argument("--progress", action="store_true", help="progress lines on stderr")
    ap.add_argument("--video", help="write one episode (GIF if the name ends .gif, else MP4) to this path")
    ap.add_argument("--video-episode", type=int, default=0, help="which episode (0-based, in run order) to record")
    ap.add_argument("--http", help="the server's HTTP API, e.g. http://127.0.0.1:8080 (hindsight images in --video)")
    ap.add_argument("-v", "--verbose", action="store_true")


def make_policy(args, action_dim: int, cameras, run_kind: str):
    if args.mode == "openpi":
        return OpenpiPolicy(args.server or "ws://127.0.0.1:8000", action_dim=action_dim,
                            replan_steps=args.replan_steps, single_connection=args.single_connection)
    if args.mode == "zenoh":
        return ZenohPolicy(args.server or "tcp/127.0.0.1:7447", prefix=args.prefix, action_dim=action_dim,
                           cameras=cameras, session_name=args.session or new_session_name(run_kind),
                           seed=args.seed, execute_steps=args.replan_steps, mode=args.zenoh_mode,
                           chunk_timeout_s=args.chunk_timeout)
    return LocalPolicy(args.mode, action_dim=action_dim, execute_steps=args.replan_steps or 5, seed=args.seed)


def setup_logging(args):
    """Our messages (logger 'fibvla') on stderr; other libraries' loggers are left alone."""
    h = logging.StreamHandler(sys.stderr)
    h.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(message)s", "%H:%M:%S"))
    log.addHandler(h)
    log.setLevel(logging.DEBUG if args.verbose else logging.INFO if args.progress else logging.WARNING)
    log.propagate = False


def reserve_stdout_for_json(enabled: bool):
    """Simulators print to stdout (also from C code): point fd 1 at stderr and return a file on the real stdout."""
    if not enabled:
        return None
    sys.stdout.flush()
    out = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    return out


def emit(result: dict, json_out):
    if json_out is not None:
        json_out.write(json.dumps(result) + "\n")
        json_out.flush()
    else:
        print(f"{result['successes']}/{result['episodes']} successes ({100 * result['success_rate']:.1f}%), "
              f"{result['steps']} steps at {result['control_loop_hz']} steps/s, "
              f"server latency {result['server_latency_ms']}")


def run_guarded(args, json_out, make, run) -> int:
    """make() -> policy; run(policy) -> result dict. Errors end the run with status 1 and a clear message
    (with --json also ONE JSON object {"error": ...}); -v adds the traceback."""
    try:
        policy = make()
        try:
            result = run(policy)
        finally:
            policy.close()
    except Exception as e:  # noqa: BLE001 - report every failure the same way
        if args.verbose:
            log.exception("failed")
        msg = f"{type(e).__name__}: {e}"
        print(f"error: {msg}", file=sys.stderr, flush=True)
        if json_out is not None:
            json_out.write(json.dumps({"mode": args.mode, "error": msg}) + "\n")
            json_out.flush()
        return 1
    emit(result, json_out)
    return 0


def summary(args, policy, episodes: list, control_time_s: float, env_step_time_s: float, extra: dict) -> dict:
    steps = sum(e["steps"] for e in episodes)
    successes = sum(1 for e in episodes if e["success"])
    st = policy.stats
    out = {
        "mode": args.mode,
        "episodes": len(episodes),
        "successes": successes,
        "success_rate": (successes / len(episodes)) if episodes else 0.0,
        "steps": steps,
        "actions_received": st.actions_received,
        "requests": st.requests,
        "observations_sent": st.observations_sent,
        "control_loop_hz": round(steps / control_time_s, 3) if control_time_s > 0 else None,
        "env_step_hz": round(steps / env_step_time_s, 3) if env_step_time_s > 0 else None,
        "server_latency_ms": percentiles(st.latencies_ms),
        "client_wait_ms": percentiles(st.round_trip_ms),
    }
    out.update(extra)
    out["per_episode"] = episodes
    return out
