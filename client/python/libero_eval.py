#!/usr/bin/env python3
"""LIBERO evaluation against a FibVLA server, as openpi's examples/libero/main.py runs it.

    .venv-sims/bin/python client/python/libero_eval.py --mode openpi --server ws://127.0.0.1:8000 --tasks 0 --episodes 1 --json
    .venv-sims/bin/python client/python/libero_eval.py --mode zenoh  --server tcp/127.0.0.1:7447 --tasks 0,3 --episodes 2 --json
    .venv-sims/bin/python client/python/libero_eval.py --mode zero   --tasks 0 --episodes 1 --max-steps 50 --json   # no server

Conventions (openpi's LIBERO example): fixed initial states task_suite.get_task_init_states(task_id)[episode],
env.seed(seed), 10 no-op steps [0]*6+[-1] after reset, render at 256x256, both cameras rotated 180 degrees and
resize_with_pad to 224x224, state = eef_pos(3) + axis-angle(eef_quat)(3) + gripper_qpos(2), 7-d actions
(6 eef deltas + gripper), success when the env reports done, step cap per suite (libero_10: 520).
See docs/simulators.md.
"""

from __future__ import annotations

import argparse
import math
import os
import pathlib
import sys
import time

os.environ.setdefault("MUJOCO_GL", "egl")  # CPU rendering through Mesa (llvmpipe); osmesa works too
if os.environ["MUJOCO_GL"] in ("egl", "osmesa"):
    os.environ.setdefault("PYOPENGL_PLATFORM", os.environ["MUJOCO_GL"])
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

import numpy as np  # noqa: E402

import fibvla_policies as fp  # noqa: E402

LIBERO_DUMMY_ACTION = [0.0] * 6 + [-1.0]
# openpi examples/libero/main.py: longest training demo + margin
MAX_STEPS = {"libero_spatial": 220, "libero_object": 280, "libero_goal": 300, "libero_10": 520, "libero_90": 400}
CAMERAS = ("image", "wrist_image")  # LeRobot LIBERO datasets' names for agentview and wrist


def quat2axisangle(quat: np.ndarray) -> np.ndarray:
    """robosuite's transform_utils.quat2axisangle (xyzw), as openpi's example copies it."""
    quat = np.array(quat, dtype=np.float64)
    quat[3] = min(max(quat[3], -1.0), 1.0)
    den = np.sqrt(1.0 - quat[3] * quat[3])
    if math.isclose(den, 0.0):
        return np.zeros(3)
    return (quat[:3] * 2.0 * math.acos(quat[3])) / den


def preprocess(obs: dict, prompt: str, size: int) -> fp.Frame:
    from openpi_client import image_tools

    def cam(key):
        img = np.ascontiguousarray(obs[key][::-1, ::-1])  # rotate 180 degrees to match training preprocessing
        return image_tools.convert_to_uint8(image_tools.resize_with_pad(img, size, size))

    state = np.concatenate((obs["robot0_eef_pos"], quat2axisangle(obs["robot0_eef_quat"]), obs["robot0_gripper_qpos"]))
    return fp.Frame(images={"image": cam("agentview_image"), "wrist_image": cam("robot0_eye_in_hand_image")},
                    state=state, prompt=prompt)


def make_env(task, resolution: int, seed: int):
    from libero.libero import get_libero_path
    from libero.libero.envs import OffScreenRenderEnv

    bddl = pathlib.Path(get_libero_path("bddl_files")) / task.problem_folder / task.bddl_file
    env = OffScreenRenderEnv(bddl_file_name=str(bddl), camera_heights=resolution, camera_widths=resolution)
    env.seed(seed)  # openpi: the seed affects object positions even with fixed initial states
    return env


def run(args, policy) -> dict:
    from libero.libero import benchmark

    np.random.seed(args.seed)
    suite = benchmark.get_benchmark_dict()[args.suite]()
    task_ids = list(range(suite.n_tasks)) if args.tasks == "all" else [int(t) for t in args.tasks.split(",")]
    max_steps = args.max_steps or MAX_STEPS.get(args.suite, 520)
    video = fp.VideoRecorder(args.video, args.http) if args.video else None
    episodes, control_s, env_s, run_idx = [], 0.0, 0.0, 0
    t_run = time.perf_counter()
    for task_id in task_ids:
        task = suite.get_task(task_id)
        init_states = suite.get_task_init_states(task_id)
        if args.episodes > len(init_states):
            raise ValueError(f"task {task_id} has {len(init_states)} initial states; --episodes {args.episodes}")
        t = time.perf_counter()
        env = make_env(task, args.render_size, args.seed)
        create_s = time.perf_counter() - t
        try:
            for ep in range(args.episodes):
                recording = video is not None and run_idx == args.video_episode
                env.reset()
                obs = env.set_init_state(init_states[ep])
                for _ in range(args.num_steps_wait):  # objects fall and settle
                    obs, _, _, _ = env.step(LIBERO_DUMMY_ACTION)
                policy.start_episode(task.language)
                req0, ep_env_s, success, step = policy.stats.requests, 0.0, False, 0
                t_ep = time.perf_counter()
                while step < max_steps:
                    frame = preprocess(obs, task.language, args.resize)
                    action = policy.act(step, frame)
                    if recording:
                        video.add([frame.images[c] for c in CAMERAS], policy.session_id, policy.new_chunk, step)
                    t = time.perf_counter()
                    obs, _, done, _ = env.step(action.tolist())
                    ep_env_s += time.perf_counter() - t
                    step += 1
                    if args.progress and step % 100 == 0:
                        print(f"  task {task_id} ep {ep} step {step}", file=sys.stderr, flush=True)
                    if done:
                        success = True
                        break
                wall = time.perf_counter() - t_ep
                policy.end_episode(success)
                control_s += wall
                env_s += ep_env_s
                episodes.append({"task_id": task_id, "task": task.language, "episode": ep, "success": success,
                                 "steps": step, "requests": policy.stats.requests - req0, "wall_s": round(wall, 3),
                                 "control_loop_hz": round(step / wall, 3) if wall else None,
                                 "env_step_hz": round(step / ep_env_s, 3) if ep_env_s else None,
                                 "env_create_s": round(create_s, 3), "session_id": policy.session_id})
                if args.progress:
                    done_n = sum(e["success"] for e in episodes)
                    print(f"task {task_id} ep {ep}: {'success' if success else 'failure'} after {step} steps "
                          f"({step / wall:.1f} steps/s); total {done_n}/{len(episodes)}", file=sys.stderr, flush=True)
                run_idx += 1
        finally:
            env.close()
    extra = {"suite": args.suite, "tasks": task_ids, "max_steps": max_steps, "render_size": args.render_size,
             "wall_s": round(time.perf_counter() - t_run, 3)}
    if video is not None:
        extra["video"] = video.save()
    return fp.summary(args, policy, episodes, control_s, env_s, extra)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    fp.add_policy_args(ap)
    ap.add_argument("--suite", default="libero_10", help="libero_10 (default), libero_spatial, libero_object, "
                                                        "libero_goal, libero_90")
    ap.add_argument("--tasks", default="all", help="comma-separated task ids, or 'all' (default)")
    ap.add_argument("--episodes", type=int, default=1, help="episodes per task (initial states 0..N-1; default 1)")
    ap.add_argument("--max-steps", type=int, default=None, help="control-step cap (default: openpi's, libero_10: 520)")
    ap.add_argument("--num-steps-wait", type=int, default=10, help="no-op steps after reset (default 10)")
    ap.add_argument("--render-size", type=int, default=256, help="LIBERO camera resolution (default 256, as openpi)")
    ap.add_argument("--resize", type=int, default=224, help="resize_with_pad target (default 224)")
    args = ap.parse_args(argv)
    fp.setup_logging(args)
    json_out = fp.reserve_stdout_for_json(args.json)  # LIBERO/robosuite print to stdout
    return fp.run_guarded(args, json_out,
                          lambda: fp.make_policy(args, action_dim=7, cameras=CAMERAS, run_kind="libero"),
                          lambda policy: run(args, policy))


if __name__ == "__main__":
    sys.exit(main())
