#!/usr/bin/env python
"""Reference fixtures for the Rust pi0 port, produced by LeRobot 0.6.1's own pi0 code.

Run (from the repo root, after tests/reference/setup.sh):

    .venv-ref/bin/python tests/reference/make_fixtures.py --out tests/fixtures

Writes (deterministic, fixed seeds; no network, no weights downloaded):

    <out>/pi0_tiny/checkpoint/   LeRobot save_pretrained output of a tiny random pi0
                                 (config.json, model.safetensors) + dims.json + the
                                 pi0 pre/post-processor pipelines (LeRobot save_pretrained)
    <out>/pi0_tiny/inputs.safetensors    batch as PI0Policy.predict_action_chunk receives it
    <out>/pi0_tiny/expected.safetensors  LeRobot outputs and captured intermediates
    <out>/pi0_tiny/meta.json             versions, seeds, slot order, shapes, notes
    <out>/pi0_full_manifest.json         every tensor of a full-size pi0 model.safetensors
                                         (built on torch's meta device)

How the model is shrunk: LeRobot only builds gemma_2b / gemma_300m + SigLIP So400m.
`shrink_pi0(dims)` (a context manager) temporarily replaces, inside
lerobot.policies.pi0.modeling_pi0, three names that PaliGemmaWithExpertModel /
PI0Pytorch look up at construction time:
  * get_gemma_config(variant)  -> GemmaConfig with the dims.json "vlm" (gemma_2b) or
    "expert" (gemma_300m) numbers (LeRobot's own GemmaConfig class);
  * PaliGemmaForConditionalGenerationWithPiGemma(config) -> edits the HF PaliGemmaConfig that
    LeRobot just built (vision tower dims, projection_dim = VLM width, vocab size) and then
    calls LeRobot's real class;
  * PiGemmaForCausalLM(config) -> sets the expert vocab size, then calls LeRobot's real class.
Everything that computes (modules, forward passes, sampler, processors) is LeRobot's /
transformers' own code; captures are made by wrapping methods / forward hooks that only
record their inputs/outputs.

This file doubles as a small library: bench_lerobot.py imports shrink_pi0 from it.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import platform
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

# --------------------------------------------------------------------------------------------
# Constants (seeds, dims)
# --------------------------------------------------------------------------------------------

TINY_DIMS = {
    "vlm": {"width": 64, "depth": 2, "mlp_dim": 96, "num_heads": 8, "num_kv_heads": 1, "head_dim": 8},
    "expert": {"width": 32, "depth": 2, "mlp_dim": 80, "num_heads": 8, "num_kv_heads": 1, "head_dim": 8},
    "vision": {
        "hidden_size": 48,
        "intermediate_size": 56,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "patch_size": 8,
    },
    "vocab_size": 1024,
    "image_size": 32,
}

SEED_CONSTRUCT = 0  # torch.manual_seed before PI0Policy(config) (LeRobot/HF default init)
SEED_WEIGHTS = 1234  # torch.manual_seed before re-randomising every parameter
SEED_INPUTS = 4321  # base seed of the per-tensor torch.Generator()s of the batch
SEED_TRAIN = 999  # base seed of train_action / train_noise

CAMERAS = [
    "observation.images.base_0_rgb",
    "observation.images.left_wrist_0_rgb",
    "observation.images.right_wrist_0_rgb",
]
STATE_DIM = 8
ACTION_DIM = 7
BATCH = 2
VALID_TOKENS = [11, 20]
TRAIN_TIME = [0.3, 0.8]

# Standard deviations used by rerandomize_() (documented in README.md / meta.json).
INIT = {
    "linear_weight": "N(0, 1/fan_in)",
    "linear_bias": "N(0, 0.1^2)",
    "conv_weight": "N(0, 1/fan_in), fan_in = in_ch*k*k",
    "conv_bias": "N(0, 0.1^2)",
    "gemma_rmsnorm_weight": "N(0, 0.3^2)  (used as 1 + w)",
    "layernorm_weight": "1 + N(0, 0.1^2)",
    "layernorm_bias": "N(0, 0.1^2)",
    "embed_tokens": "N(0, (1/width)) i.e. std 1/sqrt(width); LeRobot multiplies by sqrt(width) -> ~unit",
    "siglip_position_embedding": "N(0, 0.5^2)",
}


# --------------------------------------------------------------------------------------------
# Shrinking LeRobot's pi0
# --------------------------------------------------------------------------------------------


@contextlib.contextmanager
def shrink_pi0(dims: dict | None, module: str = "lerobot.policies.pi0.modeling_pi0"):
    """While active, PI0Policy(...) / PI0Policy.from_pretrained(...) build a model with `dims`.

    dims=None is a no-op (full size). Restores LeRobot's module globals on exit. `module` is the
    modeling module whose globals are replaced (pi05's has the same three names).
    """
    if dims is None:
        yield
        return
    import importlib

    mp = importlib.import_module(module)

    orig_get = mp.get_gemma_config
    orig_pali = mp.PaliGemmaForConditionalGenerationWithPiGemma
    orig_expert = mp.PiGemmaForCausalLM
    vocab = int(dims["vocab_size"])

    def get_gemma_config(variant):
        orig_get(variant)  # keep LeRobot's validation of the variant name
        key = {"gemma_2b": "vlm", "gemma_300m": "expert"}[variant]
        return mp.GemmaConfig(**dims[key])

    def paligemma_ctor(config):
        vc = config.vision_config
        if vc.image_size != int(dims["image_size"]):
            raise ValueError(
                f"config.image_resolution ({vc.image_size}) != dims.json image_size ({dims['image_size']})"
            )
        v = dims["vision"]
        vc.hidden_size = int(v["hidden_size"])
        vc.intermediate_size = int(v["intermediate_size"])
        vc.num_hidden_layers = int(v["num_hidden_layers"])
        vc.num_attention_heads = int(v["num_attention_heads"])
        vc.patch_size = int(v["patch_size"])
        width = config.text_config.hidden_size  # already the shrunk VLM width
        vc.projection_dim = width
        config.projection_dim = width
        config.hidden_size = width
        config.text_config.vocab_size = vocab
        config.vocab_size = vocab
        config._vocab_size = vocab  # noqa: SLF001  (LeRobot sets this private field too)
        config.image_token_index = vocab  # LeRobot: image_token_index == vocab size (never used by pi0)
        config.text_config.num_image_tokens = (vc.image_size // vc.patch_size) ** 2
        return orig_pali(config)

    def expert_ctor(config):
        config.vocab_size = vocab
        return orig_expert(config)

    mp.get_gemma_config = get_gemma_config
    mp.PaliGemmaForConditionalGenerationWithPiGemma = paligemma_ctor
    mp.PiGemmaForCausalLM = expert_ctor
    try:
        yield
    finally:
        mp.get_gemma_config = orig_get
        mp.PaliGemmaForConditionalGenerationWithPiGemma = orig_pali
        mp.PiGemmaForCausalLM = orig_expert


def make_tiny_config(device="cpu"):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0.configuration_pi0 import PI0Config

    res = TINY_DIMS["image_size"]
    input_features = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, res, res)) for cam in CAMERAS}
    input_features["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    output_features = {"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))}
    return PI0Config(
        image_resolution=(res, res),
        chunk_size=50,
        n_action_steps=50,
        max_state_dim=32,
        max_action_dim=32,
        num_inference_steps=10,
        tokenizer_max_length=48,
        dtype="float32",
        device=device,
        input_features=input_features,
        output_features=output_features,
    )


def rerandomize_(policy, seed: int) -> dict:
    """Overwrite every parameter with seeded random values; returns per-kind counts."""
    from torch import nn

    from lerobot.policies.pi_gemma import PiGemmaRMSNorm

    gen = torch.Generator().manual_seed(seed)
    touched = {}
    counts = {}

    def fill_(p, std, mean=0.0, kind=""):
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float32) * std + mean)
        touched[id(p)] = kind
        counts[kind] = counts.get(kind, 0) + 1

    for name, mod in policy.named_modules():
        if isinstance(mod, nn.Linear):
            fill_(mod.weight, 1.0 / math.sqrt(mod.in_features), kind="linear_weight")
            if mod.bias is not None:
                fill_(mod.bias, 0.1, kind="linear_bias")
        elif isinstance(mod, nn.Conv2d):
            fan_in = mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1]
            fill_(mod.weight, 1.0 / math.sqrt(fan_in), kind="conv_weight")
            if mod.bias is not None:
                fill_(mod.bias, 0.1, kind="conv_bias")
        elif isinstance(mod, nn.LayerNorm):
            fill_(mod.weight, 0.1, mean=1.0, kind="layernorm_weight")
            fill_(mod.bias, 0.1, kind="layernorm_bias")
        elif isinstance(mod, PiGemmaRMSNorm):
            assert mod.dense is None
            fill_(mod.weight, 0.3, kind="gemma_rmsnorm_weight")
        elif isinstance(mod, nn.Embedding):
            if name.endswith("position_embedding"):
                fill_(mod.weight, 0.5, kind="siglip_position_embedding")
            else:
                fill_(mod.weight, 1.0 / math.sqrt(mod.embedding_dim), kind="embed_tokens")
    missing = [n for n, p in policy.named_parameters(remove_duplicate=False) if id(p) not in touched]
    if missing:
        raise RuntimeError(f"parameters not re-randomised: {missing}")
    return counts


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


@contextlib.contextmanager
def offline_tokenizer_stub():
    """The pi0 processor factory loads google/paligemma-3b-pt-224 with AutoTokenizer at construction.

    There is no network here, so AutoTokenizer.from_pretrained is replaced by a stub while the
    factory runs. TokenizerProcessorStep.get_config() only serialises tokenizer_name and the
    padding/truncation settings, so the saved policy_preprocessor.json is exactly what LeRobot
    writes with the real tokenizer.
    """
    import lerobot.processor.tokenizer_processor as tp

    class _Stub:
        name_or_path = None

        def __call__(self, *a, **k):  # pragma: no cover - never used
            raise RuntimeError("tokenizer stub: no tokenizer available offline")

    class _AutoTokenizerStub:
        @staticmethod
        def from_pretrained(name, *a, **k):
            s = _Stub()
            s.name_or_path = name
            return s

    orig = tp.AutoTokenizer
    tp.AutoTokenizer = _AutoTokenizerStub
    try:
        yield
    finally:
        tp.AutoTokenizer = orig


# --------------------------------------------------------------------------------------------
# Batch
# --------------------------------------------------------------------------------------------


def _gen(offset: int, base: int = SEED_INPUTS) -> torch.Generator:
    return torch.Generator().manual_seed(base + offset)


def make_inputs() -> dict[str, torch.Tensor]:
    b = BATCH
    inputs = {}
    inputs["observation.images.base_0_rgb"] = torch.rand((b, 3, 24, 40), generator=_gen(1), dtype=torch.float32)
    inputs["observation.images.left_wrist_0_rgb"] = torch.rand(
        (b, 3, 32, 32), generator=_gen(2), dtype=torch.float32
    )
    # observation.images.right_wrist_0_rgb deliberately absent (missing camera -> masked slot)
    inputs["observation.state"] = torch.randn((b, STATE_DIM), generator=_gen(3), dtype=torch.float32)
    tokens = torch.zeros((b, 48), dtype=torch.int64)
    mask = torch.zeros((b, 48), dtype=torch.bool)
    g = _gen(4)
    for row, n in enumerate(VALID_TOKENS):
        tokens[row, 0] = 2  # BOS
        tokens[row, 1:n] = torch.randint(3, 1024, (n - 1,), generator=g, dtype=torch.int64)
        mask[row, :n] = True
    inputs["observation.language.tokens"] = tokens
    inputs["observation.language.attention_mask"] = mask
    inputs["noise"] = torch.randn((b, 50, 32), generator=_gen(5), dtype=torch.float32)
    # training-loss inputs
    inputs["train_action"] = torch.randn((b, 50, ACTION_DIM), generator=_gen(1, SEED_TRAIN), dtype=torch.float32)
    inputs["train_noise"] = torch.randn((b, 50, 32), generator=_gen(2, SEED_TRAIN), dtype=torch.float32)
    inputs["train_time"] = torch.tensor(TRAIN_TIME, dtype=torch.float32)
    # raw (un-normalised) state for the normalizer fixture
    inputs["raw_state"] = torch.randn((b, STATE_DIM), generator=_gen(3, SEED_TRAIN), dtype=torch.float32) * 2.0 + 0.5
    return inputs


def lerobot_batch_dtypes(config, stats, inputs) -> dict[str, torch.dtype]:
    """The dtype of each observation tensor as LeRobot's own pi0 preprocessor outputs it.

    Runs a fresh `make_pi0_pre_post_processors` pipeline on row 0 of the batch (unbatched, plus a
    task string). Offline, the tokenizer is a stand-in returning what a Hugging Face tokenizer
    returns with return_tensors="pt" (int64 input_ids and attention_mask); every other step,
    including TokenizerProcessorStep's cast of the mask, is LeRobot's. Draws no random numbers.
    """
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    class _HfLikeTokenizer:
        def __call__(self, text, max_length, **_):
            ids = torch.zeros((len(text), max_length), dtype=torch.int64)
            mask = torch.zeros((len(text), max_length), dtype=torch.int64)
            ids[:, 0], mask[:, 0] = 2, 1
            return {"input_ids": ids, "attention_mask": mask}

    with offline_tokenizer_stub():
        pre, _ = make_pi0_pre_post_processors(config, dataset_stats=stats)
    (tok_step,) = [s for s in pre.steps if type(s).__name__ == "TokenizerProcessorStep"]
    tok_step.input_tokenizer = _HfLikeTokenizer()
    raw = {k: v[0].clone() for k, v in inputs.items() if k.startswith("observation.images.") or k == "observation.state"}
    raw["task"] = "pick up the cube"
    out = pre(raw)
    return {k: v.dtype for k, v in out.items() if k.startswith("observation.") and isinstance(v, torch.Tensor)}


def check_native_dtypes(batch: dict[str, torch.Tensor], lerobot: dict[str, torch.dtype]) -> None:
    """Each observation tensor of the fixture batch has the dtype LeRobot's preprocessor gives it."""
    obs = {k: v.dtype for k, v in batch.items() if k.startswith("observation.")}
    if obs != lerobot:
        raise RuntimeError(f"fixture batch dtypes {obs} differ from LeRobot's preprocessor output {lerobot}")


def make_dataset_stats() -> dict[str, dict[str, torch.Tensor]]:
    s = torch.arange(STATE_DIM, dtype=torch.float32)
    a = torch.arange(ACTION_DIM, dtype=torch.float32)
    return {
        "observation.state": {"mean": 0.25 * s - 0.5, "std": 0.5 + 0.125 * s},
        "action": {"mean": 0.1 * a - 0.3, "std": 0.2 + 0.3 * a},
    }


# --------------------------------------------------------------------------------------------
# Capture (records inputs/outputs of LeRobot methods; never changes what they compute)
# --------------------------------------------------------------------------------------------


class Capture:
    def __init__(self, policy):
        self.policy = policy
        self.rec: dict = {"images": None, "prefix": None, "kv": None, "steps": [], "suffix": [], "time_emb": []}
        self.hooks = []
        self._installed = []

    def _wrap(self, obj, attr, make):
        had_own = attr in obj.__dict__  # module globals: yes; bound methods of instances: no
        orig = getattr(obj, attr)
        setattr(obj, attr, make(orig))
        self._installed.append((obj, attr, orig, had_own))

    def __enter__(self):
        import lerobot.policies.pi0.modeling_pi0 as mp

        pol = self.policy
        model = pol.model
        pwe = model.paligemma_with_expert
        rec = self.rec

        def w_pre(orig):
            def f(batch):
                images, masks = orig(batch)
                rec["images"] = ([t.detach().clone() for t in images], [m.detach().clone() for m in masks])
                return images, masks

            return f

        def w_embed_prefix(orig):
            def f(*a, **k):
                embs, pad, att = orig(*a, **k)
                rec["prefix"] = (embs.detach().clone(), pad.detach().clone(), att.detach().clone())
                return embs, pad, att

            return f

        def w_pwe_forward(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                inputs_embeds = k.get("inputs_embeds")
                if inputs_embeds is not None and inputs_embeds[1] is None and k.get("use_cache"):
                    kv = [(kk.detach().clone(), vv.detach().clone()) for kk, vv, _ in out[1]]
                    rec["kv"] = kv
                return out

            return f

        def w_denoise(orig):
            def f(*a, **k):
                x_t = k["x_t"].detach().clone()
                t = k["timestep"].detach().clone()
                v = orig(*a, **k)
                rec["steps"].append((x_t, t, v.detach().clone()))
                return v

            return f

        def w_embed_suffix(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["suffix"].append(out[0].detach().clone())
                return out

            return f

        def w_sinus(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["time_emb"].append(out.detach().clone())
                return out

            return f

        def w_sample(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["actions_padded"] = out.detach().clone()
                return out

            return f

        self._wrap(pol, "_preprocess_images", w_pre)
        self._wrap(model, "embed_prefix", w_embed_prefix)
        self._wrap(pwe, "forward", w_pwe_forward)
        self._wrap(model, "denoise_step", w_denoise)
        self._wrap(model, "embed_suffix", w_embed_suffix)
        self._wrap(model, "sample_actions", w_sample)
        self._wrap(mp, "create_sinusoidal_pos_embedding", w_sinus)

        # forward hooks: per-layer outputs (read-only)
        rec["vlm_layers"] = []
        rec["expert_layers"] = []
        rec["siglip_out"] = []
        for i, layer in enumerate(pwe.paligemma.model.language_model.layers):
            self.hooks.append(
                layer.register_forward_hook(lambda m, a, o, i=i: rec["vlm_layers"].append((i, o.detach().clone())))
            )
        for i, layer in enumerate(pwe.gemma_expert.model.layers):
            self.hooks.append(
                layer.register_forward_hook(
                    lambda m, a, o, i=i: rec["expert_layers"].append((i, o.detach().clone()))
                )
            )
        post_ln = pwe.paligemma.model.vision_tower.vision_model.post_layernorm
        self.hooks.append(post_ln.register_forward_hook(lambda m, a, o: rec["siglip_out"].append(o.detach().clone())))
        return self

    def __exit__(self, *exc):
        for h in self.hooks:
            h.remove()
        for obj, attr, orig, had_own in reversed(self._installed):
            if had_own:
                setattr(obj, attr, orig)
            else:
                delattr(obj, attr)
        return False


def run_reference(policy, inputs):
    """Runs LeRobot's predict_action_chunk + training forward with captures. Returns dict of tensors."""
    import lerobot.policies.pi0.modeling_pi0 as mp

    batch = {
        k: inputs[k]
        for k in [
            "observation.images.base_0_rgb",
            "observation.images.left_wrist_0_rgb",
            "observation.state",
            "observation.language.tokens",
            "observation.language.attention_mask",
        ]
    }
    orig_sinus = mp.create_sinusoidal_pos_embedding
    with Capture(policy) as cap:
        actions = policy.predict_action_chunk(dict(batch), noise=inputs["noise"].clone())
    rec = cap.rec
    assert mp.create_sinusoidal_pos_embedding is orig_sinus and "denoise_step" not in policy.model.__dict__

    # ---- training forward: PI0Policy.forward with noise/time injected through sample_noise/sample_time
    model = policy.model
    captured_losses = {}
    orig_forward = model.forward

    def fwd(*a, **k):
        out = orig_forward(*a, **k)
        captured_losses["elements"] = out.detach().clone()
        return out

    model.sample_noise = lambda shape, device: inputs["train_noise"].clone().to(device)
    model.sample_time = lambda bsize, device: inputs["train_time"].clone().to(device)
    model.forward = fwd
    try:
        with torch.no_grad():
            train_batch = dict(batch)
            train_batch["action"] = inputs["train_action"].clone()
            loss, loss_dict = policy.forward(train_batch)
    finally:
        for attr in ("sample_noise", "sample_time", "forward"):
            del model.__dict__[attr]

    return actions, rec, loss, loss_dict, captured_losses["elements"]


# --------------------------------------------------------------------------------------------
# Main
# --------------------------------------------------------------------------------------------


# Real-time chunking cases: (schedule, inference_delay, execution_horizon,
# max_guidance_weight, steps already executed of the previous chunk or None,
# leftover length when not chunk - executed). They cover every schedule, a
# horizon capped by a short leftover and a delay past the horizon.
RTC_CASES = [
    ("LINEAR", 2, 10, 10.0, 3, None),
    ("EXP", 3, 8, 5.0, 5, None),
    ("ONES", 0, 12, 10.0, 3, None),
    ("ZEROS", 4, 6, 2.0, 10, None),
    ("LINEAR", 2, 10, 10.0, 3, 6),
    ("LINEAR", 12, 8, 10.0, 3, None),
]
SEED_RTC = 2024


def make_rtc_cases(policy, inputs, actions):
    """LeRobot's guided RTC (`predict_action_chunk(..., inference_delay=,
    prev_chunk_left_over=, execution_horizon=)`) on the tiny model: the
    leftover is the plain run's chunk (model space) from `executed` on, plus
    noise so that guidance has something to pull towards."""
    from lerobot.configs import RTCAttentionSchedule
    from lerobot.policies.rtc.configuration_rtc import RTCConfig

    batch = {k: v for k, v in inputs.items() if k.startswith("observation.")}
    tensors, cases = {}, []
    for i, (schedule, delay, horizon, beta, executed, length) in enumerate(RTC_CASES):
        g = torch.Generator().manual_seed(SEED_RTC + i)
        left = actions[:, executed:, :].clone()
        if length is not None:
            left = left[:, :length, :]
        left = (left + 0.3 * torch.randn(left.shape, generator=g, dtype=torch.float32)).contiguous()
        policy.config.rtc_config = RTCConfig(
            prefix_attention_schedule=RTCAttentionSchedule[schedule],
            max_guidance_weight=beta,
            execution_horizon=horizon,
        )
        policy.init_rtc_processor()
        out = policy.predict_action_chunk(
            dict(batch),
            noise=inputs["noise"].clone(),
            inference_delay=delay,
            prev_chunk_left_over=left.clone(),
            execution_horizon=horizon,
        )
        tensors[f"case{i}.prev_chunk_left_over"] = left
        tensors[f"case{i}.actions"] = out.contiguous()
        cases.append({"schedule": schedule.lower(), "inference_delay": delay, "execution_horizon": horizon,
                      "max_guidance_weight": beta, "leftover_steps": int(left.shape[1]),
                      "max_abs_change_vs_plain": float((out - actions).abs().max())})
    policy.config.rtc_config = None
    policy.init_rtc_processor()
    return tensors, cases


def build_tiny_policy():
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    config = make_tiny_config()
    torch.manual_seed(SEED_CONSTRUCT)
    with shrink_pi0(TINY_DIMS):
        policy = PI0Policy(config)
    counts = rerandomize_(policy, SEED_WEIGHTS)
    policy.eval()
    return policy, counts


def full_manifest(tiny_keys: list[str]) -> list[dict]:
    """Full-size pi0 (gemma_2b + gemma_300m + SigLIP So400m) on the meta device."""
    import re

    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi0.configuration_pi0 import PI0Config
    from lerobot.policies.pi0.modeling_pi0 import PI0Policy

    feats = {
        cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for cam in CAMERAS
    }
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(32,))
    config = PI0Config(
        device="cpu",
        dtype="float32",
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))},
    )
    config.device = "meta"  # PI0Policy ends with self.model.to(config.device)
    with torch.device("meta"):
        policy = PI0Policy(config)
    sd = policy.state_dict()
    # safetensors.save_model drops tensors that share storage; on meta every storage pointer is 0,
    # so detect tying by parameter identity instead.
    seen = {}
    for n, p in policy.named_parameters(remove_duplicate=False):
        seen.setdefault(id(p), []).append(n)
    shared = [v for v in seen.values() if len(v) > 1]
    if shared:
        raise RuntimeError(f"tied parameters in full model (save_model would drop one): {shared}")
    st_dtype = {torch.float32: "F32", torch.bfloat16: "BF16", torch.float16: "F16"}
    manifest = [{"name": k, "shape": list(v.shape), "dtype": st_dtype[v.dtype]} for k, v in sd.items()]

    def pattern(k):
        return re.sub(r"\.layers\.\d+\.", ".layers.N.", k)

    full_pat = {pattern(m["name"]) for m in manifest}
    tiny_pat = {pattern(k) for k in tiny_keys}
    if full_pat != tiny_pat:
        raise RuntimeError(f"key structure differs: full-only {full_pat - tiny_pat}, tiny-only {tiny_pat - full_pat}")
    return sorted(manifest, key=lambda m: m["name"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="tests/fixtures", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()

    t_start = time.time()
    torch.set_num_threads(args.threads)

    import importlib.metadata as md

    import safetensors
    import transformers
    from safetensors.torch import load_file, save_file

    from lerobot.policies.pi0.modeling_pi0 import PI0Policy
    from lerobot.policies.pi0.processor_pi0 import make_pi0_pre_post_processors

    out: Path = args.out
    tiny = out / "pi0_tiny"
    ckpt = tiny / "checkpoint"
    if ckpt.exists():
        shutil.rmtree(ckpt)
    ckpt.mkdir(parents=True)

    # ---------------- tiny model + checkpoint ----------------
    policy, init_counts = build_tiny_policy()
    policy.save_pretrained(ckpt)
    (ckpt / "dims.json").write_text(json.dumps(TINY_DIMS, indent=2) + "\n")

    sd = policy.state_dict()
    saved = load_file(str(ckpt / "model.safetensors"))
    if set(saved) != set(sd):
        raise RuntimeError(f"save_pretrained dropped/added keys: {set(sd) ^ set(saved)}")
    for k in sd:
        if not torch.equal(saved[k], sd[k]):
            raise RuntimeError(f"saved tensor differs: {k}")
    lm = "model.paligemma_with_expert.paligemma.lm_head.weight"
    emb = "model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight"
    tied_in_memory = (
        policy.model.paligemma_with_expert.paligemma.lm_head.weight
        is policy.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight
    )

    # processors (LeRobot's pi0 factory), with made-up dataset stats
    stats = make_dataset_stats()
    with offline_tokenizer_stub():
        pre, post = make_pi0_pre_post_processors(policy.config, dataset_stats=stats)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    # ---------------- reference run ----------------
    inputs = make_inputs()
    actions, rec, loss, loss_dict, loss_elems = run_reference(policy, inputs)

    # Reload the saved checkpoint with LeRobot's from_pretrained and check it reproduces the run.
    with shrink_pi0(TINY_DIMS), contextlib.redirect_stdout(sys.stderr):
        reloaded = PI0Policy.from_pretrained(str(ckpt))
    reloaded.config.device = "cpu"
    actions_reloaded = reloaded.predict_action_chunk(
        {k: v for k, v in inputs.items() if k.startswith("observation.")}, noise=inputs["noise"].clone()
    )
    reload_max_diff = float((actions_reloaded - actions).abs().max())
    reload_embed_is_lm_head = bool(
        torch.equal(
            reloaded.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight, saved[lm]
        )
    )
    reload_embed_is_embed = bool(
        torch.equal(
            reloaded.model.paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight, saved[emb]
        )
    )
    del reloaded

    # ---------------- assemble tensors ----------------
    images, img_masks = rec["images"]
    present = [c for c in CAMERAS if c in inputs]
    missing = [c for c in CAMERAS if c not in inputs]
    slot_order = present + missing
    assert len(images) == len(slot_order)

    expected: dict[str, torch.Tensor] = {}
    expected["actions"] = actions.contiguous()
    expected["actions_padded"] = rec["actions_padded"].contiguous()
    for cam, img in zip(slot_order, images, strict=True):
        expected[f"images_preprocessed.{cam.split('.')[-1]}"] = img.contiguous()
    expected["image_masks"] = torch.stack(img_masks, 0).to(torch.uint8)  # [n_slots, B], slot order
    prefix_embs, prefix_pad, prefix_att = rec["prefix"]
    expected["prefix_embs"] = prefix_embs
    expected["prefix_pad_masks"] = prefix_pad.to(torch.uint8)
    kv = rec["kv"]
    for layer_idx, (k, v) in enumerate(kv):
        expected[f"prefix_k_layer{layer_idx}"] = k.contiguous()
        expected[f"prefix_v_layer{layer_idx}"] = v.contiguous()
    n_steps = len(rec["steps"])
    assert n_steps == 10
    for s, (x_t, t, v) in enumerate(rec["steps"]):
        expected[f"x_t_step_{s}"] = x_t
        expected[f"time_step_{s}"] = t.contiguous()
        expected[f"velocity_step_{s}"] = v
        expected[f"suffix_embs_step_{s}"] = rec["suffix"][s]
        expected[f"time_emb_step_{s}"] = rec["time_emb"][s].contiguous()  # float64, before the cast
    # per-layer hidden states (outputs of each decoder layer, before the final norm)
    n_vlm = TINY_DIMS["vlm"]["depth"]
    vlm_layers = rec["vlm_layers"]
    assert len(vlm_layers) == n_vlm, len(vlm_layers)  # only the prefix pass runs the VLM layers
    for i, o in vlm_layers:
        expected[f"prefix_hidden_layer{i}"] = o
    n_exp = TINY_DIMS["expert"]["depth"]
    assert len(rec["expert_layers"]) == n_exp * n_steps
    for i, o in rec["expert_layers"][:n_exp]:
        expected[f"suffix_hidden_step0_layer{i}"] = o
    assert len(rec["siglip_out"]) == len(slot_order)
    for cam, o in zip(slot_order, rec["siglip_out"], strict=True):
        expected[f"siglip_out.{cam.split('.')[-1]}"] = o
    expected["train_loss"] = loss.detach().clone().reshape(())
    expected["train_loss_elements"] = loss_elems.contiguous()  # [B,50,32], before slicing to 7 dims

    # processors: normalizer on raw state, unnormalizer on actions (LeRobot steps themselves)
    from lerobot.lerobot_types import TransitionKey
    from lerobot.processor import NormalizerProcessorStep

    norm_step = [s for s in pre.steps if isinstance(s, NormalizerProcessorStep)][0]
    tr = norm_step({TransitionKey.OBSERVATION: {"observation.state": inputs["raw_state"].clone()}})
    expected["normalized_raw_state"] = tr[TransitionKey.OBSERVATION]["observation.state"].contiguous()
    expected["actions_unnormalized"] = post(actions.clone()).contiguous()

    # ---------------- sanity checks ----------------
    checks = {}
    dt = -1.0 / 10
    x = inputs["noise"].clone()
    for s in range(n_steps):
        assert torch.equal(expected[f"x_t_step_{s}"], x), f"x_t_step_{s} mismatch"
        x = x + dt * expected[f"velocity_step_{s}"]
    checks["euler_recompute_equal"] = bool(torch.equal(x, expected["actions_padded"]))
    checks["euler_recompute_max_abs_diff"] = float((x - expected["actions_padded"]).abs().max())
    checks["actions_is_padded_slice"] = bool(torch.equal(expected["actions"], expected["actions_padded"][:, :, :ACTION_DIM]))
    checks["train_loss_equals_mean_of_sliced_elements"] = bool(
        torch.equal(expected["train_loss"], loss_elems[:, :, :ACTION_DIM].mean())
    )
    checks["reload_from_pretrained_max_abs_diff"] = reload_max_diff
    checks["reload_embed_tokens_equals_file_embed_tokens"] = reload_embed_is_embed
    checks["reload_embed_tokens_equals_file_lm_head"] = reload_embed_is_lm_head
    checks["lm_head_tied_to_embed_tokens_in_memory"] = bool(tied_in_memory)
    for name, t in expected.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise RuntimeError(f"non-finite values in {name}")
    if not checks["euler_recompute_equal"]:
        raise RuntimeError(f"Euler recompute mismatch: {checks}")
    if reload_max_diff != 0.0:
        print(f"WARNING: from_pretrained reload differs by {reload_max_diff}", file=sys.stderr)

    # ---------------- write tensors ----------------
    # The batch keeps the dtypes LeRobot's preprocessor gives it (bool attention mask, int64
    # tokens, float32 images/state): inputs.safetensors is what a user's save_file(batch) holds.
    inputs_out = {k: v.contiguous() for k, v in inputs.items()}
    native_dtypes = lerobot_batch_dtypes(policy.config, stats, inputs)
    check_native_dtypes(inputs_out, native_dtypes)
    save_file(inputs_out, str(tiny / "inputs.safetensors"))
    save_file(expected, str(tiny / "expected.safetensors"))

    # ---------------- manifest ----------------
    manifest = full_manifest(list(sd.keys()))
    (out / "pi0_full_manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")
    n_params_full = sum(math.prod(m["shape"]) for m in manifest)

    # ---------------- meta ----------------
    np_ = int(prefix_embs.shape[1])
    a = expected["actions"]
    meta = {
        "generator": "tests/reference/make_fixtures.py",
        "versions": {
            "python": platform.python_version(),
            "lerobot": md.version("lerobot"),
            "torch": torch.__version__,
            "transformers": transformers.__version__,
            "safetensors": safetensors.__version__,
            "numpy": np.__version__,
        },
        "torch_num_threads": args.threads,
        "seeds": {
            "construct (torch.manual_seed before PI0Policy(config))": SEED_CONSTRUCT,
            "weights (torch.Generator for re-randomisation, named_modules order)": SEED_WEIGHTS,
            "inputs (torch.Generator().manual_seed(SEED+i) per tensor)": SEED_INPUTS,
            "train (torch.Generator().manual_seed(SEED+i) per tensor)": SEED_TRAIN,
        },
        "dims": TINY_DIMS,
        "init": INIT,
        "init_counts": init_counts,
        "config": {
            "image_resolution": [32, 32],
            "chunk_size": 50,
            "n_action_steps": 50,
            "max_state_dim": 32,
            "max_action_dim": 32,
            "num_inference_steps": 10,
            "tokenizer_max_length": 48,
            "dtype": "float32",
            "state_dim": STATE_DIM,
            "action_dim": ACTION_DIM,
            "cameras_in_config_order": CAMERAS,
        },
        "camera_slot_order_in_prefix": slot_order,
        "camera_slot_present": [c in inputs for c in slot_order],
        "image_tokens_per_slot": int((32 // 8) ** 2),
        "lang_len": 48,
        "Np": np_,
        "prefix_layout": "[slot0 16 tokens | slot1 16 | slot2 16 | 48 language tokens]",
        "valid_language_tokens_per_row": VALID_TOKENS,
        "n_valid_prefix_per_row": prefix_pad.sum(1).tolist(),
        "prefix_att_masks": "all 0 (bool) for every prefix token",
        "suffix_len": 51,
        "bool_storage": "inputs keep LeRobot's dtypes (observation.language.attention_mask is bool); the expected prefix_pad_masks and image_masks are stored as uint8 (1 = valid)",
        "inputs_dtypes_checked_against_lerobot_preprocessor": {
            k: str(v).replace("torch.", "") for k, v in sorted(native_dtypes.items())
        },
        "kv_cache_shape": list(kv[0][0].shape),
        "kv_cache_note": "[B, num_kv_heads, Np, head_dim]; K after RoPE (prefix positions cumsum(pad)-1), V as projected",
        "time_values": [float(expected[f"time_step_{s}"][0]) for s in range(n_steps)],
        "dt": dt,
        "train": {
            "function": "PI0Policy.forward(batch) with policy.model.sample_noise/sample_time replaced by lambdas returning train_noise/train_time",
            "action_padding": "train_action [2,50,7] zero-padded to [2,50,32] by PI0Policy.prepare_action (pad_vector)",
            "loss_elements": "PI0Pytorch.forward return value: F.mse_loss(u_t, v_t, reduction='none') [2,50,32], u_t = noise - actions_padded",
            "loss": "losses[:, :, :7].mean() over all B*50*7 elements",
            "loss_per_dim": loss_dict["loss_per_dim"],
        },
        "processor_files": sorted(p.name for p in ckpt.iterdir() if p.name.startswith("policy_")),
        "dataset_stats": {k: {kk: vv.tolist() for kk, vv in v.items()} for k, v in stats.items()},
        "stats": {
            "max_abs_actions": float(a.abs().max()),
            "mean_abs_actions": float(a.abs().mean()),
            "std_actions": float(a.std()),
            "max_abs_actions_padded": float(expected["actions_padded"].abs().max()),
            "max_abs_velocity": max(float(expected[f"velocity_step_{s}"].abs().max()) for s in range(n_steps)),
            "train_loss": float(expected["train_loss"]),
        },
        "checks": checks,
        "checkpoint_tensor_count": len(sd),
        "full_manifest_tensor_count": len(manifest),
        "full_manifest_param_count": n_params_full,
        "tensors": {
            "inputs": {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")} for k, v in inputs_out.items()},
            "expected": {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")} for k, v in expected.items()},
        },
        "sha256": {
            str(p.relative_to(tiny)): sha256_file(p)
            for p in sorted([tiny / "inputs.safetensors", tiny / "expected.safetensors", ckpt / "model.safetensors"])
        },
    }
    (tiny / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")

    # ---------------- real-time chunking (after everything above: no effect on it) ----------------
    rtc_tensors, rtc_cases = make_rtc_cases(policy, inputs, actions)
    save_file(rtc_tensors, str(tiny / "rtc.safetensors"))
    (tiny / "rtc.json").write_text(json.dumps({
        "generator": "tests/reference/make_fixtures.py (make_rtc_cases)",
        "function": "PI0Policy.predict_action_chunk(batch, noise=inputs.noise, inference_delay=d, "
                    "prev_chunk_left_over=caseN.prev_chunk_left_over, execution_horizon=E) with "
                    "config.rtc_config = RTCConfig(schedule, max_guidance_weight, execution_horizon=E)",
        "leftover": "model (normalised) space, [B, T, action_dim]: the plain run's actions from step "
                    "`executed` on plus 0.3 * randn (torch.Generator seed SEED_RTC + case)",
        "cases": rtc_cases,
    }, indent=2) + "\n")

    print(json.dumps({"stats": meta["stats"], "checks": checks, "Np": np_, "slot_order": slot_order,
                      "manifest_count": len(manifest), "seconds": round(time.time() - t_start, 1)}, indent=2))


if __name__ == "__main__":
    main()
