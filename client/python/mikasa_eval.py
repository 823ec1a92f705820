#!/usr/bin/env python3
"""MIKASA-Robo-VLA evaluation against a FibVLA server (same loop and modes as libero_eval.py).

    export VK_ICD_FILENAMES=/usr/share/vulkan/icd.d/lvp_icd.json     # set by default if unset
    .venv-mikasa/bin/python client/python/mikasa_eval.py --mode zenoh  --server tcp/127.0.0.1:7447 --episodes 5 --json
    .venv-mikasa/bin/python client/python/mikasa_eval.py --mode openpi --server ws://127.0.0.1:8000 --episodes 5 --json
    .venv-mikasa/bin/python client/python/mikasa_eval.py --mode random --episodes 2 --json    # no server

Conventions (mikasa_robo_suite.vla.benchmarking, the canonical benchmark): gym.make(env_id, num_envs=1,
obs_mode="rgb", control_mode="pd_ee_delta_pose", reward_mode="normalized_dense", render_mode="all") with the
CPU simulation and render backends, apply_mikasa_vla_wrappers(include_overlays=False), episode i seeded
4242424242 + i, run until terminated or truncated (max_episode_steps; RememberColor3-VLA-v0: 25), success if
info["success"] was true at any step. Observation: rgb (1,128,128,6) = base camera (-> "image") and hand camera
(-> "wrist_image"), upright (no rotation), resize_with_pad to 224; proprio (1,7) = eef xyz + rpy + gripper
-> state. Action: 7-d pd_ee_delta_pose. The prompt is the env's LANGUAGE_INSTRUCTION.

Tasks that need a run-time asset download (every ShellGame* task: ManiSkill's ycb) fail with a clear error.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import time

os.environ.setdefault("VK_ICD_FILENAMES", "/usr/share/vulkan/icd.d/lvp_icd.json")  # Mesa lavapipe (>= 24.3)
os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")  # never wait on stdin for an asset download
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import fibvla_policies as fp  # noqa: E402

START_SEED = 4242424242  # mikasa_robo_suite.vla.benchmarking.START_SEED
CAMERAS = ("image", "wrist_image")


def patch_cuda_sync():
    """mani_skill 3.0.0b15 calls torch.cuda.synchronize() unconditionally in _get_obs_sensor_data,
    which raises 'Found no NVIDIA driver' on a CPU-only machine. Make it a no-op there."""
    import torch

    if not torch.cuda.is_available():
        torch.cuda.synchronize = lambda *args, **kwargs: None


def make_env(env_id: str, sim_backend: str):
    import gymnasium as gym

    import mikasa_robo_suite.vla.memory_envs  # noqa: F401  (registers the VLA env ids)
    from mikasa_robo_suite.vla.utils.apply_wrappers import apply_mikasa_vla_wrappers

    backend = {"sim_backend": sim_backend, "render_backend": "cpu" if sim_backend == "cpu" else "gpu"}
    try:
        env = gym.make(env_id, num_envs=1, obs_mode="rgb", control_mode="pd_ee_delta_pose",
                       reward_mode="normalized_dense", render_mode="all", **backend)
    except Exception as e:  # noqa: BLE001
        raise RuntimeError(f"cannot create {env_id}: {type(e).__name__}: {e}\n(every ShellGame* task needs the ManiSkill "
                         "'ycb' asset download, which is not available from a package registry)") from e
    return apply_mikasa_vla_wrappers(env, include_overlays=False)


def to_numpy(x):
    return x.detach().cpu().numpy() if hasattr(x, "detach") else np.asarray(x)


def first(x) -> bool:
    return bool(to_numpy(x).reshape(-1)[0]) if x is not None else False


def preprocess(obs: dict, prompt: str, size: int) -> fp.Frame:
    from openpi_client import image_tools

    rgb = to_numpy(obs["rgb"])[0]  # (H, W, 6): base camera then hand camera, upright
    images = {"image": rgb[..., :3], "wrist_image": rgb[..., 3:6]}
    images = {k: image_tools.resize_with_pad(np.ascontiguousarray(v), size, size) for k, v in images.items()}
    return fp.Frame(images=images, state=to_numpy(obs["proprio"])[0].astype(np.float64), prompt=prompt)


def run(args, policy) -> dict:
    import torch

    env_ids = args.envs.split(",")
    video = fp.VideoRecorder(args.video, args.http, fps=10) if args.video else None
    episodes, control_s, env_s, run_idx = [], 0.0, 0.0, 0
    t_run = time.perf_counter()
    for env_id in env_ids:
        t = time.perf_counter()
        env = make_env(env_id, args.sim_backend)
        create_s = time.perf_counter() - t
        prompt = args.prompt or getattr(env.unwrapped, "LANGUAGE_INSTRUCTION", "") or env_id
        max_steps = args.max_steps or int(env.max_episode_steps)
        try:
            for ep in range(args.episodes):
                recording = video is not None and run_idx == args.video_episode
                seed = args.seed + ep
                obs, _ = env.reset(seed=seed)
                policy.start_episode(prompt)
                req0, ep_env_s, success, step = policy.stats.requests, 0.0, False, 0
                t_ep = time.perf_counter()
                while step < max_steps:
                    frame = preprocess(obs, prompt, args.resize)
                    action = policy.act(step, frame)
                    if recording:
                        video.add([frame.images[c] for c in CAMERAS], policy.session_id, policy.new_chunk, step)
                    t = time.perf_counter()
                    obs, _, terminated, truncated, info = env.step(torch.as_tensor(action, dtype=torch.float32)[None])
                    ep_env_s += time.perf_counter() - t
                    step += 1
                    success = success or first(info.get("success"))
                    if first(terminated) or first(truncated):
                        break
                wall = time.perf_counter() - t_ep
                policy.end_episode(success)
                control_s += wall
                env_s += ep_env_s
                episodes.append({"env_id": env_id, "episode": ep, "seed": seed, "success": success, "steps": step,
                                 "requests": policy.stats.requests - req0, "wall_s": round(wall, 3),
                                 "control_loop_hz": round(step / wall, 3) if wall else None,
                                 "env_step_hz": round(step / ep_env_s, 3) if ep_env_s else None,
                                 "env_create_s": round(create_s, 3), "session_id": policy.session_id})
                if args.progress:
                    print(f"{env_id} ep {ep} (seed {seed}): {'success' if success else 'failure'} after {step} steps "
                          f"({step / wall:.1f} steps/s)", file=sys.stderr, flush=True)
                run_idx += 1
        finally:
            env.close()
    extra = {"envs": env_ids, "wall_s": round(time.perf_counter() - t_run, 3)}
    if video is not None:
        extra["video"] = video.save()
    return fp.summary(args, policy, episodes, control_s, env_s, extra)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    fp.add_policy_args(ap)
    ap.set_defaults(seed=START_SEED)
    ap.add_argument("--envs", default="RememberColor3-VLA-v0", help="comma-separated MIKASA-Robo-VLA env ids")
    ap.add_argument("--episodes", type=int, default=1, help="episodes per env (seeds --seed + i; default 1)")
    ap.add_argument("--max-steps", type=int, default=None, help="step cap (default: the env's max_episode_steps)")
    ap.add_argument("--prompt", help="override the env's language instruction")
    ap.add_argument("--resize", type=int, default=224, help="resize_with_pad target (default 224)")
    ap.add_argument("--sim-backend", default="cpu", help="ManiSkill sim backend: cpu (default) or gpu")
    args = ap.parse_args(argv)
    fp.setup_logging(args)
    json_out = fp.reserve_stdout_for_json(args.json)
    patch_cuda_sync()
    return fp.run_guarded(args, json_out,
                          lambda: fp.make_policy(args, action_dim=7, cameras=CAMERAS, run_kind="mikasa"),
                          lambda policy: run(args, policy))


if __name__ == "__main__":
    sys.exit(main())
