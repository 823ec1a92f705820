#!/usr/bin/env python
"""Reference fixtures for the Rust pi0.5 port, produced by LeRobot 0.6.1's own `policies/pi05` code.

Run (from the repo root, after tests/reference/setup.sh):

    .venv-ref/bin/python tests/reference/make_fixtures_pi05.py --out tests/fixtures

Writes (deterministic, fixed seeds; no network, no weights downloaded):

    <out>/pi05_tiny/checkpoint/   LeRobot save_pretrained output of a tiny random pi0.5 + dims.json
                                  + LeRobot's pi0.5 pre/post-processor pipelines (QUANTILES stats)
    <out>/pi05_tiny/inputs.safetensors    the batch PI05Policy.predict_action_chunk receives
    <out>/pi05_tiny/expected.safetensors  LeRobot outputs and captured intermediates
    <out>/pi05_tiny/meta.json             versions, seeds, dims, prompts made by LeRobot's processor
    <out>/pi05_full_manifest.json         every tensor of a full-size pi0.5 state dict (meta device)

The model is shrunk exactly as make_fixtures.py shrinks pi0 (`shrink_pi0(dims, module=...)`
replaces get_gemma_config / PaliGemmaForConditionalGenerationWithPiGemma / PiGemmaForCausalLM
inside lerobot.policies.pi05.modeling_pi05 while PI05Policy is built). Vocabulary 256 instead of
pi0's 1024 keeps the files small. Every parameter is then re-randomised, the expert's adaRMS
`dense` layers and the VLM's RMSNorm weights included (LeRobot zero-initialises the dense
weights, which would make scale/shift/gate constant and hide bugs in them).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import platform
import re
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_fixtures import (  # noqa: E402
    CAMERAS,
    _gen,
    make_rtc_cases,
    offline_tokenizer_stub,
    sha256_file,
    shrink_pi0,
)

MODULE = "lerobot.policies.pi05.modeling_pi05"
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
    "vocab_size": 256,
    "image_size": 32,
}
SEED_CONSTRUCT = 0
SEED_WEIGHTS = 5678
SEED_INPUTS = 8765
STATE_DIM = 8
ACTION_DIM = 7
BATCH = 2
MAX_TOKENS = 200
VALID_TOKENS = [11, 40]
TRAIN_TIME = [0.3, 0.8]

INIT = {
    "linear_weight": "N(0, 1/fan_in)",
    "linear_bias": "N(0, 0.1^2)",
    "adarms_dense_weight": "N(0, 1/fan_in)  (expert input/post-attention/final norm: Linear(width, 3*width))",
    "adarms_dense_bias": "N(0, 0.1^2)",
    "conv_weight": "N(0, 1/fan_in), fan_in = in_ch*k*k",
    "conv_bias": "N(0, 0.1^2)",
    "gemma_rmsnorm_weight": "N(0, 0.3^2)  (VLM norms, used as 1 + w)",
    "layernorm_weight": "1 + N(0, 0.1^2)",
    "layernorm_bias": "N(0, 0.1^2)",
    "embed_tokens": "N(0, 1/width)",
    "siglip_position_embedding": "N(0, 0.5^2)",
}


def make_config(device="cpu"):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config

    res = TINY_DIMS["image_size"]
    feats = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, res, res)) for cam in CAMERAS}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return PI05Config(
        image_resolution=(res, res),
        chunk_size=50,
        n_action_steps=50,
        max_state_dim=32,
        max_action_dim=32,
        num_inference_steps=10,
        tokenizer_max_length=MAX_TOKENS,
        dtype="float32",
        device=device,
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
    )


def rerandomize_(policy, seed: int) -> dict:
    from torch import nn

    from lerobot.policies.pi_gemma import PiGemmaRMSNorm

    gen = torch.Generator().manual_seed(seed)
    touched, counts = {}, {}

    def fill_(p, std, mean=0.0, kind=""):
        with torch.no_grad():
            p.copy_(torch.randn(p.shape, generator=gen, dtype=torch.float32) * std + mean)
        touched[id(p)] = kind
        counts[kind] = counts.get(kind, 0) + 1

    for name, mod in policy.named_modules():
        if isinstance(mod, nn.Linear):
            dense = name.endswith("layernorm.dense") or name.endswith("norm.dense")
            fill_(mod.weight, 1.0 / math.sqrt(mod.in_features), kind="adarms_dense_weight" if dense else "linear_weight")
            if mod.bias is not None:
                fill_(mod.bias, 0.1, kind="adarms_dense_bias" if dense else "linear_bias")
        elif isinstance(mod, nn.Conv2d):
            fan_in = mod.in_channels * mod.kernel_size[0] * mod.kernel_size[1]
            fill_(mod.weight, 1.0 / math.sqrt(fan_in), kind="conv_weight")
            if mod.bias is not None:
                fill_(mod.bias, 0.1, kind="conv_bias")
        elif isinstance(mod, nn.LayerNorm):
            fill_(mod.weight, 0.1, mean=1.0, kind="layernorm_weight")
            fill_(mod.bias, 0.1, kind="layernorm_bias")
        elif isinstance(mod, PiGemmaRMSNorm):
            if mod.dense is None:  # adaRMS norms: their dense child is visited as an nn.Linear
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


def make_dataset_stats():
    s = torch.arange(STATE_DIM, dtype=torch.float32)
    a = torch.arange(ACTION_DIM, dtype=torch.float32)
    return {
        "observation.state": {"q01": -1.0 - 0.25 * s, "q99": 0.5 + 0.5 * s},
        "action": {"q01": -0.5 - 0.1 * a, "q99": 0.3 + 0.4 * a},
    }


def make_inputs():
    b = BATCH
    x = {}
    x["observation.images.base_0_rgb"] = torch.rand((b, 3, 24, 40), generator=_gen(1, SEED_INPUTS))
    x["observation.images.left_wrist_0_rgb"] = torch.rand((b, 3, 32, 32), generator=_gen(2, SEED_INPUTS))
    # right_wrist_0_rgb deliberately absent (masked slot)
    x["observation.state"] = torch.rand((b, STATE_DIM), generator=_gen(3, SEED_INPUTS)) * 2.0 - 1.0
    tokens = torch.zeros((b, MAX_TOKENS), dtype=torch.int64)
    mask = torch.zeros((b, MAX_TOKENS), dtype=torch.bool)
    g = _gen(4, SEED_INPUTS)
    vocab = TINY_DIMS["vocab_size"]
    for row, n in enumerate(VALID_TOKENS):
        tokens[row, 0] = 2
        tokens[row, 1:n] = torch.randint(3, vocab, (n - 1,), generator=g, dtype=torch.int64)
        mask[row, :n] = True
    x["observation.language.tokens"] = tokens
    x["observation.language.attention_mask"] = mask
    x["noise"] = torch.randn((b, 50, 32), generator=_gen(5, SEED_INPUTS))
    x["raw_state"] = torch.randn((b, STATE_DIM), generator=_gen(6, SEED_INPUTS)) * 1.5
    # training-loss inputs
    x["train_action"] = torch.randn((b, 50, ACTION_DIM), generator=_gen(7, SEED_INPUTS))
    x["train_noise"] = torch.randn((b, 50, 32), generator=_gen(8, SEED_INPUTS))
    x["train_time"] = torch.tensor(TRAIN_TIME, dtype=torch.float32)
    return x


def training_loss(policy, batch, inputs):
    """PI05Policy.forward(batch + action) with sample_noise / sample_time replaced by the fixture's
    (instance attributes, removed afterwards), as make_fixtures.py does for pi0."""
    model = policy.model
    model.sample_noise = lambda shape, device: inputs["train_noise"].clone().to(device)
    model.sample_time = lambda bsize, device: inputs["train_time"].clone().to(device)
    try:
        with torch.no_grad():
            loss, _ = policy.forward(dict(batch, action=inputs["train_action"].clone()))
    finally:
        del model.__dict__["sample_noise"], model.__dict__["sample_time"]
    return loss.detach().clone().reshape(())


class RecordingTokenizer:
    """Stands in for the PaliGemma tokenizer offline: records the prompt LeRobot's pi0.5 steps
    produced and returns int64 ids/mask like a Hugging Face tokenizer."""

    def __init__(self):
        self.texts = []

    def __call__(self, text, max_length, **_):
        self.texts.extend(text)
        ids = torch.zeros((len(text), max_length), dtype=torch.int64)
        m = torch.zeros((len(text), max_length), dtype=torch.int64)
        ids[:, 0], m[:, 0] = 2, 1
        return {"input_ids": ids, "attention_mask": m}


def prompt_cases(pre, inputs):
    """LeRobot's pi0.5 preprocessor on raw states (normalizer, then the state-discretising prompt
    step, then the tokenizer): the prompt text and the normalised state. Plus the prompt step
    alone on edge states (bin edges, ±1, outside [-1, 1])."""
    from lerobot.lerobot_types import TransitionKey
    from lerobot.policies.pi05.processor_pi05 import Pi05PrepareStateTokenizerProcessorStep

    (tok_step,) = [s for s in pre.steps if type(s).__name__ == "TokenizerProcessorStep"]
    rec = RecordingTokenizer()
    tok_step.input_tokenizer = rec
    cases = []
    tasks = ["pick_up the cube\n", "  stack blocks  "]
    dtypes = None
    for i, task in enumerate(tasks):
        raw = {k: v[i].clone() for k, v in inputs.items() if k.startswith("observation.images.")}
        raw["observation.state"] = inputs["raw_state"][i].clone()
        raw["task"] = task
        out = pre(raw)
        dtypes = {k: str(v.dtype).replace("torch.", "") for k, v in out.items()
                  if k.startswith("observation.") and isinstance(v, torch.Tensor)}
        cases.append({"task": task, "raw_state": inputs["raw_state"][i].tolist(),
                      "normalized_state": out["observation.state"].reshape(-1).tolist(),
                      "prompt": rec.texts[-1]})
    step = Pi05PrepareStateTokenizerProcessorStep(max_state_dim=32)
    edges = torch.tensor([[-1.0, 1.0, -1.5, 1.5, 0.0, -0.9921875, 0.9921875, 0.99999],
                          [-0.0078125, 0.0078125, 0.5, -0.5, 0.25, -0.25, 1e-7, -1e-7]])
    for i in range(edges.shape[0]):
        tr = {TransitionKey.OBSERVATION: {"observation.state": edges[i : i + 1]},
              TransitionKey.COMPLEMENTARY_DATA: {"task": ["edge case"]}}
        out = step(tr)
        cases.append({"task": "edge case", "normalized_state": edges[i].tolist(),
                      "prompt": out[TransitionKey.COMPLEMENTARY_DATA]["task"][0]})
    return cases, dtypes


class Capture:
    """Records inputs/outputs of LeRobot's methods; never changes what they compute."""

    def __init__(self, policy):
        self.policy, self.rec, self.hooks, self.installed = policy, {"steps": [], "suffix": [], "temb": []}, [], []

    def _wrap(self, obj, attr, make):
        had_own = attr in obj.__dict__
        orig = getattr(obj, attr)
        setattr(obj, attr, make(orig))
        self.installed.append((obj, attr, orig, had_own))

    def __enter__(self):
        import importlib

        mp = importlib.import_module(MODULE)
        model = self.policy.model
        pwe = model.paligemma_with_expert
        rec = self.rec

        def w_prefix(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["prefix"] = tuple(t.detach().clone() for t in out)
                return out
            return f

        def w_pwe(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                emb = k.get("inputs_embeds")
                if emb is not None and emb[1] is None and k.get("use_cache"):
                    rec["kv"] = [(kk.detach().clone(), vv.detach().clone()) for kk, vv, _ in out[1]]
                return out
            return f

        def w_denoise(orig):
            def f(*a, **k):
                x_t, t = k["x_t"].detach().clone(), k["timestep"].detach().clone()
                v = orig(*a, **k)
                rec["steps"].append((x_t, t, v.detach().clone()))
                return v
            return f

        def w_suffix(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["suffix"].append((out[0].detach().clone(), out[3].detach().clone()))
                return out
            return f

        def w_sinus(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["temb"].append(out.detach().clone())
                return out
            return f

        def w_sample(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["actions_padded"] = out.detach().clone()
                return out
            return f

        self._wrap(model, "embed_prefix", w_prefix)
        self._wrap(pwe, "forward", w_pwe)
        self._wrap(model, "denoise_step", w_denoise)
        self._wrap(model, "embed_suffix", w_suffix)
        self._wrap(model, "sample_actions", w_sample)
        self._wrap(mp, "create_sinusoidal_pos_embedding", w_sinus)
        rec["expert_layers"] = []
        for i, layer in enumerate(pwe.gemma_expert.model.layers):
            self.hooks.append(layer.register_forward_hook(
                lambda m, a, o, i=i: rec["expert_layers"].append((i, o.detach().clone()))))
        return self

    def __exit__(self, *exc):
        for h in self.hooks:
            h.remove()
        for obj, attr, orig, had_own in reversed(self.installed):
            if had_own:
                setattr(obj, attr, orig)
            else:
                delattr(obj, attr)
        return False


def full_manifest(tiny_keys):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.pi05.configuration_pi05 import PI05Config
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy

    feats = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 224, 224)) for cam in CAMERAS}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(32,))
    config = PI05Config(device="cpu", dtype="float32", input_features=feats,
                        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))})
    config.device = "meta"
    with torch.device("meta"):
        policy = PI05Policy(config)
    seen = {}
    for n, p in policy.named_parameters(remove_duplicate=False):
        seen.setdefault(id(p), []).append(n)
    shared = [v for v in seen.values() if len(v) > 1]
    if shared:
        raise RuntimeError(f"tied parameters in full model: {shared}")
    st = {torch.float32: "F32", torch.bfloat16: "BF16", torch.float16: "F16"}
    manifest = [{"name": k, "shape": list(v.shape), "dtype": st[v.dtype]} for k, v in policy.state_dict().items()]

    def pattern(k):
        return re.sub(r"\.layers\.\d+\.", ".layers.N.", k)

    if {pattern(m["name"]) for m in manifest} != {pattern(k) for k in tiny_keys}:
        raise RuntimeError("full and tiny pi0.5 key structures differ")
    return sorted(manifest, key=lambda m: m["name"])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="tests/fixtures", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    t0 = time.time()
    torch.set_num_threads(args.threads)

    import importlib.metadata as md

    import transformers
    from safetensors.torch import load_file, save_file

    from lerobot.lerobot_types import TransitionKey
    from lerobot.policies.pi05.modeling_pi05 import PI05Policy
    from lerobot.policies.pi05.processor_pi05 import make_pi05_pre_post_processors
    from lerobot.processor import NormalizerProcessorStep

    tiny = args.out / "pi05_tiny"
    ckpt = tiny / "checkpoint"
    if ckpt.exists():
        shutil.rmtree(ckpt)
    ckpt.mkdir(parents=True)

    torch.manual_seed(SEED_CONSTRUCT)
    with shrink_pi0(TINY_DIMS, module=MODULE):
        policy = PI05Policy(make_config())
    counts = rerandomize_(policy, SEED_WEIGHTS)
    policy.eval()
    policy.save_pretrained(ckpt)
    (ckpt / "dims.json").write_text(json.dumps(TINY_DIMS, indent=2) + "\n")
    sd = policy.state_dict()
    saved = load_file(str(ckpt / "model.safetensors"))
    if set(saved) != set(sd) or any(not torch.equal(saved[k], sd[k]) for k in sd):
        raise RuntimeError("save_pretrained changed the state dict")

    stats = make_dataset_stats()
    with offline_tokenizer_stub():
        pre, post = make_pi05_pre_post_processors(policy.config, dataset_stats=stats)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    inputs = make_inputs()
    batch = {k: v.clone() for k, v in inputs.items() if k.startswith("observation.")}
    with Capture(policy) as cap:
        actions = policy.predict_action_chunk(dict(batch), noise=inputs["noise"].clone())
    rec = cap.rec

    with shrink_pi0(TINY_DIMS, module=MODULE), contextlib.redirect_stdout(sys.stderr):
        reloaded = PI05Policy.from_pretrained(str(ckpt))
    reload_diff = float((reloaded.predict_action_chunk(dict(batch), noise=inputs["noise"].clone()) - actions).abs().max())
    del reloaded

    exp = {"actions": actions.contiguous(), "actions_padded": rec["actions_padded"].contiguous()}
    embs, pad, _att = rec["prefix"]
    exp["prefix_embs"] = embs.contiguous()
    exp["prefix_pad_masks"] = pad.to(torch.uint8)
    k0, v0 = rec["kv"][0]
    exp["prefix_k_layer0"], exp["prefix_v_layer0"] = k0.contiguous(), v0.contiguous()
    assert len(rec["steps"]) == 10
    for s, (x_t, t, v) in enumerate(rec["steps"]):
        exp[f"time_step_{s}"] = t.contiguous()
        exp[f"velocity_step_{s}"] = v.contiguous()
        exp[f"adarms_cond_step_{s}"] = rec["suffix"][s][1].contiguous()
        exp[f"time_emb_step_{s}"] = rec["temb"][s].contiguous()
    exp["suffix_embs_step_0"] = rec["suffix"][0][0].contiguous()
    n_exp = TINY_DIMS["expert"]["depth"]
    for i, o in rec["expert_layers"][:n_exp]:
        exp[f"suffix_hidden_step0_layer{i}"] = o.contiguous()

    norm = [s for s in pre.steps if isinstance(s, NormalizerProcessorStep)][0]
    tr = norm({TransitionKey.OBSERVATION: {"observation.state": inputs["raw_state"].clone()}})
    exp["normalized_raw_state"] = tr[TransitionKey.OBSERVATION]["observation.state"].contiguous()
    exp["actions_unnormalized"] = post(actions.clone()).contiguous()
    exp["train_loss"] = training_loss(policy, batch, inputs)

    x = inputs["noise"].clone()
    for s in range(10):
        x = x + (-1.0 / 10) * exp[f"velocity_step_{s}"]
    checks = {"euler_recompute_equal": bool(torch.equal(x, exp["actions_padded"])),
              "reload_from_pretrained_max_abs_diff": reload_diff,
              "actions_is_padded_slice": bool(torch.equal(exp["actions"], exp["actions_padded"][:, :, :ACTION_DIM]))}
    if not checks["euler_recompute_equal"] or reload_diff != 0.0:
        raise RuntimeError(f"checks failed: {checks}")
    for name, t in exp.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise RuntimeError(f"non-finite {name}")

    with offline_tokenizer_stub():
        pre2, _ = make_pi05_pre_post_processors(policy.config, dataset_stats=stats)
    prompts, native = prompt_cases(pre2, inputs)
    obs = {k: str(v.dtype).replace("torch.", "") for k, v in batch.items()}
    if obs != native:
        raise RuntimeError(f"fixture batch dtypes {obs} differ from LeRobot's preprocessor output {native}")

    save_file({k: v.contiguous() for k, v in inputs.items()}, str(tiny / "inputs.safetensors"))
    save_file(exp, str(tiny / "expected.safetensors"))
    manifest = full_manifest(list(sd.keys()))
    (args.out / "pi05_full_manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")

    meta = {
        "generator": "tests/reference/make_fixtures_pi05.py",
        "versions": {"python": platform.python_version(), "lerobot": md.version("lerobot"),
                     "torch": torch.__version__, "transformers": transformers.__version__, "numpy": np.__version__},
        "torch_num_threads": args.threads,
        "seeds": {"construct": SEED_CONSTRUCT, "weights": SEED_WEIGHTS, "inputs": SEED_INPUTS},
        "dims": TINY_DIMS,
        "init": INIT,
        "init_counts": counts,
        "camera_slot_order_in_prefix": CAMERAS,
        "valid_language_tokens_per_row": VALID_TOKENS,
        "n_valid_prefix_per_row": pad.sum(1).tolist(),
        "Np": int(embs.shape[1]),
        "inputs_dtypes_checked_against_lerobot_preprocessor": native,
        "dataset_stats": {k: {kk: vv.tolist() for kk, vv in v.items()} for k, v in stats.items()},
        "prompt_cases": prompts,
        "checks": checks,
        "stats": {"max_abs_actions": float(actions.abs().max()), "mean_abs_actions": float(actions.abs().mean()),
                  "max_abs_adarms_cond": max(float(exp[f"adarms_cond_step_{s}"].abs().max()) for s in range(10)),
                  "train_loss": float(exp["train_loss"])},
        "train": "PI05Policy.forward(batch + {action: train_action}) with model.sample_noise / sample_time "
                 "returning train_noise / train_time; losses[:, :, :7].mean()",
        "checkpoint_tensor_count": len(sd),
        "full_manifest_tensor_count": len(manifest),
        "full_manifest_param_count": sum(math.prod(m["shape"]) for m in manifest),
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")} for k, v in exp.items()},
        "sha256": {str(p.relative_to(tiny)): sha256_file(p)
                   for p in [tiny / "inputs.safetensors", tiny / "expected.safetensors", ckpt / "model.safetensors"]},
    }
    (tiny / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")

    # Real-time chunking, after everything above (no effect on it): make_fixtures.py's six cases
    # with PI05Policy (LeRobot's guided sampling shares euler_integrate with pi0).
    rtc_tensors, rtc_cases = make_rtc_cases(policy, inputs, actions)
    save_file(rtc_tensors, str(tiny / "rtc.safetensors"))
    (tiny / "rtc.json").write_text(json.dumps({
        "generator": "tests/reference/make_fixtures_pi05.py (make_fixtures.make_rtc_cases)",
        "function": "PI05Policy.predict_action_chunk(batch, noise=inputs.noise, inference_delay=d, "
                    "prev_chunk_left_over=caseN.prev_chunk_left_over, execution_horizon=E) with "
                    "config.rtc_config = RTCConfig(schedule, max_guidance_weight, execution_horizon=E)",
        "cases": rtc_cases,
    }, indent=2) + "\n")
    print(json.dumps({"stats": meta["stats"], "checks": checks, "Np": meta["Np"],
                      "manifest_count": len(manifest), "seconds": round(time.time() - t0, 1)}, indent=2))


if __name__ == "__main__":
    main()
