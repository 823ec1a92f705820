#!/usr/bin/env python3
"""Adds a caption strip (panel names, control step) on top of a VideoRecorder MP4.

    .venv-sims/bin/python docs/media/label_video.py RAW.mp4 OUT.mp4 [--fps 20]

The input is what `libero_eval.py --video` writes: one frame per control step,
panels of 224 px side by side (agentview | wrist | server hindsight).
"""
import argparse

import imageio.v2 as iio
import numpy as np
from PIL import Image, ImageDraw

LABELS = ["agentview (image)", "wrist (wrist_image)", "server hindsight (image)"]
PANEL = 224


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("src")
    ap.add_argument("dst")
    ap.add_argument("--fps", type=int, default=20)
    args = ap.parse_args()
    frames = []
    for step, f in enumerate(iio.get_reader(args.src)):
        strip = Image.new("RGB", (f.shape[1], 18), (20, 20, 20))
        d = ImageDraw.Draw(strip)
        for i, text in enumerate(LABELS):
            d.text((6 + PANEL * i, 3), text, fill=(230, 230, 230))
        d.text((f.shape[1] - 64, 3), f"step {step:3d}", fill=(255, 210, 90))
        frames.append(np.concatenate([np.asarray(strip), f], axis=0))
    iio.mimwrite(args.dst, frames, fps=args.fps, macro_block_size=1)
    print(f"{args.dst}: {len(frames)} frames")


if __name__ == "__main__":
    main()
