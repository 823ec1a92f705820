#!/usr/bin/env python
"""Times LeRobot's own PI0Policy / PI05Policy / SmolVLAPolicy.predict_action_chunk (config.json's
type picks it) on a LeRobot-layout checkpoint directory.

    .venv-ref/bin/python tests/reference/bench_lerobot.py CKPT_DIR [--threads 2] [--iters 10] [--warmup 2]

CKPT_DIR holds config.json + model.safetensors as written by LeRobot's save_pretrained. If it also
holds a dims.json (schema in tests/reference/README.md, e.g. tests/fixtures/pi0_tiny/checkpoint/dims.json),
the model is shrunk with the same technique as make_fixtures.py (shrink_pi0) before loading, so a
small random checkpoint loads into LeRobot's code. Without dims.json the full gemma_2b/gemma_300m
model is built. A smolvla checkpoint takes its VLM's configuration from vlm_config.json beside
config.json (make_fixtures_smolvla.offline_vlm stands in for the hub).

The batch is built from the checkpoint's config: every VISUAL input feature present as a
float32 [B,3,R,R] image in [0,1] at the model's resolution R (config.image_resolution, so no
resize runs), observation.state of the configured STATE shape, tokenizer_max_length language
tokens (BOS + random ids, `--valid-tokens` valid, right padded) and fixed noise. Everything is fed
as predict_action_chunk receives it after the preprocessor. Device: CPU.

Prints exactly one JSON object on stdout:
  {"median_ms":..,"p90_ms":..,"iters":..,"threads":..,"torch":..,"lerobot":..,  + a few extra fields}
Everything else (LeRobot's load messages) goes to stderr.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib.metadata as md
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_fixtures import shrink_pi0  # noqa: E402
from make_fixtures_smolvla import offline_vlm  # noqa: E402


def build_batch(config, batch_size: int, valid_tokens: int, seed: int, vocab: int):
    from lerobot.configs import FeatureType

    g = torch.Generator().manual_seed(seed)
    res = tuple(getattr(config, "image_resolution", None) or config.resize_imgs_with_padding)
    batch = {}
    for key, feat in config.input_features.items():
        if feat.type == FeatureType.VISUAL:
            batch[key] = torch.rand((batch_size, 3, *res), generator=g, dtype=torch.float32)
        elif feat.type == FeatureType.STATE:
            batch[key] = torch.randn((batch_size, *feat.shape), generator=g, dtype=torch.float32)
    length = int(config.tokenizer_max_length)
    n = max(1, min(valid_tokens, length))
    tokens = torch.zeros((batch_size, length), dtype=torch.int64)
    tokens[:, 0] = 2
    tokens[:, 1:n] = torch.randint(3, min(vocab, 1024), (batch_size, n - 1), generator=g)
    mask = torch.zeros((batch_size, length), dtype=torch.bool)
    mask[:, :n] = True
    batch["observation.language.tokens"] = tokens
    batch["observation.language.attention_mask"] = mask
    noise = torch.randn(
        (batch_size, config.chunk_size, config.max_action_dim), generator=g, dtype=torch.float32
    )
    return batch, noise


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--batch", type=int, default=1)
    ap.add_argument("--valid-tokens", type=int, default=20)
    ap.add_argument("--dtype", choices=["float32", "bfloat16"], default=None, help="override config.dtype")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--stages", action="store_true",
                    help="also time pi0's stages (embed_prefix, the prefix pass, the denoise steps)")
    args = ap.parse_args()

    torch.set_num_threads(args.threads)

    from lerobot.configs import PreTrainedConfig
    # Importing the policies registers their config types.
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    ckpt = args.checkpoint
    dims_path = ckpt / "dims.json"
    dims = json.loads(dims_path.read_text()) if dims_path.exists() else None

    t0 = time.perf_counter()
    with contextlib.redirect_stdout(sys.stderr):
        config = PreTrainedConfig.from_pretrained(str(ckpt))
        config.device = "cpu"
        if args.dtype is not None:
            config.dtype = args.dtype
        if config.type == "smolvla":
            vlm = json.loads((ckpt / "vlm_config.json").read_text())
            with offline_vlm({config.vlm_model_name: vlm}):
                policy = SmolVLAPolicy.from_pretrained(str(ckpt), config=config)
            vocab_smol = int(vlm["text_config"]["vocab_size"])
        else:
            if config.type == "pi05":
                policy_class, module = PI05Policy, "lerobot.policies.pi05.modeling_pi05"
            else:
                policy_class, module = PI0Policy, "lerobot.policies.pi0.modeling_pi0"
            with shrink_pi0(dims, module):
                policy = policy_class.from_pretrained(str(ckpt), config=config)
    policy.eval()
    load_s = time.perf_counter() - t0
    vocab = int(dims["vocab_size"]) if dims is not None else 257152
    if config.type == "smolvla":
        vocab = vocab_smol
    batch, noise = build_batch(policy.config, args.batch, args.valid_tokens, args.seed, vocab)

    stage_ms = {"vision": 0.0, "prefix": 0.0, "denoise": 0.0}
    if args.stages:
        # pi0 / pi0.5's sample_actions: embed_prefix (the vision tower and
        # the language embedding), one paligemma_with_expert.forward over
        # the prefix, then denoise_step per Euler step (which calls the
        # same forward for the suffix: counted as denoise only).
        model = policy.model
        inside = {"denoise": False}

        def timed(fn, stage):
            def wrapper(*a, **kw):
                if stage == "prefix" and inside["denoise"]:
                    return fn(*a, **kw)
                t = time.perf_counter()
                if stage == "denoise":
                    inside["denoise"] = True
                try:
                    return fn(*a, **kw)
                finally:
                    if stage == "denoise":
                        inside["denoise"] = False
                    stage_ms[stage] += (time.perf_counter() - t) * 1000.0
            return wrapper

        model.embed_prefix = timed(model.embed_prefix, "vision")
        model.paligemma_with_expert.forward = timed(model.paligemma_with_expert.forward, "prefix")
        model.denoise_step = timed(model.denoise_step, "denoise")

    def once():
        return policy.predict_action_chunk({k: v for k, v in batch.items()}, noise=noise.clone())

    for _ in range(args.warmup):
        once()
    times, stages = [], {k: [] for k in stage_ms}
    for _ in range(args.iters):
        for k in stage_ms:
            stage_ms[k] = 0.0
        t = time.perf_counter()
        out = once()
        times.append((time.perf_counter() - t) * 1000.0)
        for k, v in stage_ms.items():
            stages[k].append(v)
    arr = np.array(times)
    n_cams = sum(1 for k in batch if k.startswith("observation.images."))
    result = {
        "median_ms": float(np.median(arr)),
        "p90_ms": float(np.percentile(arr, 90)),
        "iters": args.iters,
        "threads": args.threads,
        "torch": torch.__version__,
        "cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "lerobot": md.version("lerobot"),
        "warmup": args.warmup,
        "min_ms": float(arr.min()),
        "mean_ms": float(arr.mean()),
        "batch": args.batch,
        "cameras": n_cams,
        "dtype": getattr(policy.config, "dtype", "float32"),
        "shrunk": dims is not None,
        "load_s": round(load_s, 3),
        "actions_shape": list(out.shape),
        "checkpoint": str(ckpt),
        "policy": config.type,
        "tokens": int(policy.config.tokenizer_max_length),
    }
    if args.stages:
        result["stages_median_ms"] = {k: float(np.median(v)) for k, v in stages.items()}
    print(json.dumps(result))


if __name__ == "__main__":
    main()
