#!/usr/bin/env python
"""Reference fixtures for the Rust SmolVLA port, produced by LeRobot 0.6.1's own `policies/smolvla` code.

Run (from the repo root, after tests/reference/setup.sh):

    .venv-ref/bin/python tests/reference/make_fixtures_smolvla.py --out tests/fixtures

Writes (deterministic, fixed seeds; no network, no weights downloaded):

    <out>/smolvla_tiny/checkpoint/   LeRobot save_pretrained output of a tiny random SmolVLA, plus
                                     vlm_config.json (the tiny SmolVLMConfig.to_dict())
    <out>/smolvla_tiny/inputs.safetensors    the batch SmolVLAPolicy.predict_action_chunk receives
    <out>/smolvla_tiny/expected.safetensors  LeRobot outputs and captured intermediates
    <out>/smolvla_tiny/meta.json             versions, seeds, sizes
    <out>/smolvla_full_manifest.json         every tensor of a full-size SmolVLA state dict (meta device)

LeRobot names the VLM only by `vlm_model_name` and reads its config (and processor) from the hub.
Nothing can be fetched here, so `AutoConfig.from_pretrained` / `AutoProcessor.from_pretrained`
inside `smolvlm_with_expert` answer from this script: the tiny SmolVLM2 config below, or, for
the full-size manifest, SmolVLM2-500M-Video-Instruct's published sizes (`FULL_VLM`). The
processor stands in only for the two token ids SmolVLAPolicy reads at construction.

Every parameter is re-randomised after construction (norms included: LeRobot/HF initialise
RMSNorm and LayerNorm weights to 1, which would hide a missing or misplaced norm).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import math
import platform
import re
import shutil
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from make_fixtures import (  # noqa: E402
    CAMERAS,
    _gen,
    make_rtc_cases,
    offline_tokenizer_stub,
    sha256_file,
)

WITH_EXPERT = "lerobot.policies.smolvla.smolvlm_with_expert"
TINY_NAME = "fibvla/tiny-smolvlm2"
FULL_NAME = "HuggingFaceTB/SmolVLM2-500M-Video-Instruct"

# A SmolVLM2 shrunk to a few thousand parameters per layer; 5 decoder layers of which the policy
# keeps 4 (layer skipping), so layers 0 and 2 self-attend and 1 and 3 cross-attend.
TINY_VLM = {
    "model_type": "smolvlm",
    "scale_factor": 2,
    "image_token_id": 255,
    "pad_token_id": 0,
    "tie_word_embeddings": False,
    "vision_config": {
        "model_type": "smolvlm_vision",
        "hidden_size": 48,
        "intermediate_size": 56,
        "num_hidden_layers": 2,
        "num_attention_heads": 4,
        "num_channels": 3,
        "image_size": 64,
        "patch_size": 8,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6,
    },
    "text_config": {
        "model_type": "llama",
        "hidden_size": 64,
        "intermediate_size": 96,
        "num_hidden_layers": 5,
        "num_attention_heads": 4,
        "num_key_value_heads": 2,
        "head_dim": 16,
        "vocab_size": 256,
        "rms_norm_eps": 1e-5,
        "hidden_act": "silu",
        "max_position_embeddings": 512,
        "rope_theta": 100000.0,
        "attention_bias": False,
        "mlp_bias": False,
        "tie_word_embeddings": False,
        "pad_token_id": 0,
    },
}

# SmolVLM2-500M-Video-Instruct's published configuration (its hub config.json), the sizes the
# Rust server builds in for that name.
FULL_VLM = {
    "model_type": "smolvlm",
    "scale_factor": 4,
    "image_token_id": 49190,
    "pad_token_id": 2,
    "tie_word_embeddings": False,
    "vision_config": {
        "model_type": "smolvlm_vision",
        "hidden_size": 768,
        "intermediate_size": 3072,
        "num_hidden_layers": 12,
        "num_attention_heads": 12,
        "num_channels": 3,
        "image_size": 512,
        "patch_size": 16,
        "hidden_act": "gelu_pytorch_tanh",
        "layer_norm_eps": 1e-6,
    },
    "text_config": {
        "model_type": "llama",
        "hidden_size": 960,
        "intermediate_size": 2560,
        "num_hidden_layers": 32,
        "num_attention_heads": 15,
        "num_key_value_heads": 5,
        "head_dim": 64,
        "vocab_size": 49280,
        "rms_norm_eps": 1e-5,
        "hidden_act": "silu",
        "max_position_embeddings": 8192,
        "rope_theta": 100000.0,
        "attention_bias": False,
        "mlp_bias": False,
        "tie_word_embeddings": False,
        "pad_token_id": 2,
    },
}

SEED_CONSTRUCT = 0
SEED_WEIGHTS = 2468
SEED_INPUTS = 1357
STATE_DIM = 8
ACTION_DIM = 7
BATCH = 2
MAX_TOKENS = 48
VALID_TOKENS = [11, 20]
TRAIN_TIME = [0.3, 0.8]
RESIZE = 64
NUM_VLM_LAYERS = 4

INIT = {
    "linear_weight": "N(0, 1/fan_in)",
    "linear_bias": "N(0, 0.1^2)",
    "conv_weight": "N(0, 1/fan_in), fan_in = in_ch*k*k",
    "conv_bias": "N(0, 0.1^2)",
    "rmsnorm_weight": "1 + N(0, 0.3^2)  (Llama RMSNorm: used as w)",
    "layernorm_weight": "1 + N(0, 0.1^2)",
    "layernorm_bias": "N(0, 0.1^2)",
    "embed_tokens": "N(0, 1/width)",
    "vision_position_embedding": "N(0, 0.5^2)",
}


@contextlib.contextmanager
def offline_vlm(configs: dict[str, dict]):
    """`AutoConfig` / `AutoProcessor.from_pretrained` in smolvlm_with_expert answer from `configs`
    (name -> SmolVLMConfig dict) instead of the hub."""
    import importlib

    from transformers import SmolVLMConfig

    mod = importlib.import_module(WITH_EXPERT)

    class _Config:
        @staticmethod
        def from_pretrained(name, *a, **k):
            return SmolVLMConfig(**copy.deepcopy(configs[name]))

    class _Processor:
        @staticmethod
        def from_pretrained(name, *a, **k):
            vocab = configs[name]["text_config"]["vocab_size"]
            return SimpleNamespace(tokenizer=SimpleNamespace(fake_image_token_id=vocab - 2,
                                                             global_image_token_id=vocab - 3))

    orig = mod.AutoConfig, mod.AutoProcessor
    mod.AutoConfig, mod.AutoProcessor = _Config, _Processor
    try:
        yield
    finally:
        mod.AutoConfig, mod.AutoProcessor = orig


def write_special_tokenizer(path: Path, policy):
    """A word-level tokenizer over the tiny vocabulary whose two image special tokens have the ids
    the policy took from its (stub) processor, `fake_image_token_id` and `global_image_token_id`:
    SmolVLM2's own tokenizer cannot be fetched, and the server looks both ids up by name."""
    from tokenizers import AddedToken, Tokenizer
    from tokenizers.models import WordLevel

    model = policy.model
    fake, glob = int(model.fake_image_token), int(model.global_image_token)
    vocab = {f"t{i}": i for i in range(TINY_VLM["text_config"]["vocab_size"]) if i not in (fake, glob)}
    vocab["<fake_token_around_image>"], vocab["<global-img>"] = fake, glob
    tok = Tokenizer(WordLevel(vocab, unk_token="t0"))
    tok.add_special_tokens([AddedToken("<fake_token_around_image>", special=True),
                            AddedToken("<global-img>", special=True)])
    if tok.token_to_id("<fake_token_around_image>") != fake or tok.token_to_id("<global-img>") != glob:
        raise RuntimeError("the special tokens did not keep their ids")
    tok.save(str(path))


def make_config(device="cpu", num_expert_layers=-1, self_attn_every_n_layers=2, image_special_tokens=False):
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig

    feats = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, RESIZE, RESIZE)) for cam in CAMERAS}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(STATE_DIM,))
    return SmolVLAConfig(
        vlm_model_name=TINY_NAME,
        load_vlm_weights=False,
        resize_imgs_with_padding=(RESIZE, RESIZE),
        num_vlm_layers=NUM_VLM_LAYERS,
        chunk_size=50,
        n_action_steps=50,
        max_state_dim=32,
        max_action_dim=32,
        num_steps=10,
        tokenizer_max_length=MAX_TOKENS,
        num_expert_layers=num_expert_layers,
        self_attn_every_n_layers=self_attn_every_n_layers,
        add_image_special_tokens=image_special_tokens,
        device=device,
        input_features=feats,
        output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(ACTION_DIM,))},
    )


def rerandomize_(policy, seed: int) -> dict:
    from torch import nn

    gen = torch.Generator().manual_seed(seed)
    touched, counts = {}, {}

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
        elif type(mod).__name__ == "LlamaRMSNorm":
            fill_(mod.weight, 0.3, mean=1.0, kind="rmsnorm_weight")
        elif isinstance(mod, nn.Embedding):
            if name.endswith("position_embedding"):
                fill_(mod.weight, 0.5, kind="vision_position_embedding")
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
        "observation.state": {"mean": 0.1 * s - 0.2, "std": 0.5 + 0.1 * s},
        "action": {"mean": -0.05 * a + 0.1, "std": 0.3 + 0.2 * a},
    }


def make_inputs():
    b = BATCH
    x = {}
    # A 24x40 image: resized to 38x64 and padded on the top (SmolVLA pads left/top, with 0).
    x["observation.images.base_0_rgb"] = torch.rand((b, 3, 24, 40), generator=_gen(1, SEED_INPUTS))
    x["observation.images.left_wrist_0_rgb"] = torch.rand((b, 3, RESIZE, RESIZE), generator=_gen(2, SEED_INPUTS))
    # right_wrist_0_rgb deliberately absent (no slot: empty_cameras = 0)
    x["observation.state"] = torch.rand((b, STATE_DIM), generator=_gen(3, SEED_INPUTS)) * 2.0 - 1.0
    tokens = torch.zeros((b, MAX_TOKENS), dtype=torch.int64)
    mask = torch.zeros((b, MAX_TOKENS), dtype=torch.bool)
    g = _gen(4, SEED_INPUTS)
    vocab = TINY_VLM["text_config"]["vocab_size"]
    for row, n in enumerate(VALID_TOKENS):
        tokens[row, 0] = 1
        tokens[row, 1:n] = torch.randint(3, vocab, (n - 1,), generator=g, dtype=torch.int64)
        mask[row, :n] = True
    x["observation.language.tokens"] = tokens
    x["observation.language.attention_mask"] = mask
    x["noise"] = torch.randn((b, 50, 32), generator=_gen(5, SEED_INPUTS))
    # training-loss inputs (their own generators: the tensors above are unchanged)
    x["train_action"] = torch.randn((b, 50, ACTION_DIM), generator=_gen(7, SEED_INPUTS))
    x["train_noise"] = torch.randn((b, 50, 32), generator=_gen(8, SEED_INPUTS))
    x["train_time"] = torch.tensor(TRAIN_TIME, dtype=torch.float32)
    return x


def training_loss(policy, batch, inputs):
    """SmolVLAPolicy.forward(batch + action, noise, time): LeRobot's training loss for the fixture's
    noise and times (no action_is_pad: the mean over the chunk and the first ACTION_DIM dims)."""
    with torch.no_grad():
        loss, _ = policy.forward(dict(batch, action=inputs["train_action"].clone()),
                                 noise=inputs["train_noise"].clone(), time=inputs["train_time"].clone())
    return loss.detach().clone().reshape(())


class Capture:
    """Records inputs/outputs of LeRobot's methods; never changes what they compute."""

    def __init__(self, policy):
        self.policy, self.rec, self.installed = policy, {"steps": [], "suffix": []}, []

    def _wrap(self, obj, attr, make):
        had_own = attr in obj.__dict__
        orig = getattr(obj, attr)
        setattr(obj, attr, make(orig))
        self.installed.append((obj, attr, orig, had_own))

    def __enter__(self):
        model = self.policy.model
        vwe = model.vlm_with_expert
        rec = self.rec

        def w_prefix(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["prefix"] = tuple(t.detach().clone() for t in out)
                return out
            return f

        def w_vwe(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                emb = k.get("inputs_embeds")
                if emb is not None and emb[1] is None and k.get("use_cache"):
                    layer = out[1].layers[0]
                    # DynamicCache holds [B, KV, L, D] (post-RoPE keys)
                    rec["kv"] = (layer.keys.detach().clone(), layer.values.detach().clone())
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
                rec["suffix"].append(out[0].detach().clone())
                return out
            return f

        def w_sample(orig):
            def f(*a, **k):
                out = orig(*a, **k)
                rec["actions_padded"] = out.detach().clone()
                return out
            return f

        self._wrap(model, "embed_prefix", w_prefix)
        self._wrap(vwe, "forward", w_vwe)
        self._wrap(model, "denoise_step", w_denoise)
        self._wrap(model, "embed_suffix", w_suffix)
        self._wrap(model, "sample_actions", w_sample)
        return self

    def __exit__(self, *exc):
        for obj, attr, orig, had_own in reversed(self.installed):
            if had_own:
                setattr(obj, attr, orig)
            else:
                delattr(obj, attr)
        return False


def full_manifest(tiny_keys):
    """smolvla_base's state dict, names and shapes, built on the meta device."""
    from lerobot.configs import FeatureType, PolicyFeature
    from lerobot.policies.smolvla.configuration_smolvla import SmolVLAConfig
    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy

    feats = {cam: PolicyFeature(type=FeatureType.VISUAL, shape=(3, 512, 512)) for cam in CAMERAS}
    feats["observation.state"] = PolicyFeature(type=FeatureType.STATE, shape=(32,))
    config = SmolVLAConfig(device="cpu", input_features=feats, load_vlm_weights=False,
                           output_features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(32,))})
    config.device = "meta"
    with offline_vlm({FULL_NAME: FULL_VLM}), torch.device("meta"):
        policy = SmolVLAPolicy(config)
    st = {torch.float32: "F32", torch.bfloat16: "BF16", torch.float16: "F16"}
    manifest = [{"name": k, "shape": list(v.shape), "dtype": st[v.dtype]} for k, v in policy.state_dict().items()]

    def pattern(k):
        return re.sub(r"\.layers\.\d+\.", ".layers.N.", k)

    if {pattern(m["name"]) for m in manifest} != {pattern(k) for k in tiny_keys}:
        raise RuntimeError("full and tiny SmolVLA key structures differ")
    return sorted(manifest, key=lambda m: m["name"])


# Prompts for the tokenizer fixture: plain, capitalised with punctuation, already ending in a
# newline, non-ASCII, a number, and one longer than MAX_TOKENS (cut by truncation).
TOKENIZER_TASKS = [
    "pick up the red cube",
    "Put the bowl on the plate.",
    "open the drawer\n",
    "déplacer le bloc → gauche",
    "stack 3 blocks",
    " ".join(["move the arm slowly to the left and then to the right"] * 6),
]


def smollm2_like_tokenizer():
    """A byte-level BPE tokenizer built the way SmolLM2's is (ByteLevel pre-tokenizer and decoder,
    no BOS added, `<|endoftext|>` / `<|im_start|>` / `<|im_end|>` at ids 0-2, `<|im_end|>` the
    pad token as SmolVLM2's pad_token_id 2 says), trained here on a few sentences: SmolVLM2's own
    tokenizer cannot be fetched."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    special = ["<|endoftext|>", "<|im_start|>", "<|im_end|>"]
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=special,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    corpus = ["pick up the cube and put it in the bowl", "open the drawer and close it",
              "move the arm to the left", "stack the blocks on the plate"] * 20
    tok.train_from_iterator(corpus, trainer)
    fast = PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<|im_end|>",
                                   eos_token="<|endoftext|>")
    return tok, fast


def write_tokenizer_cases(out: Path):
    """LeRobot's SmolVLA preprocessor (make_smolvla_pre_post_processors: its newline step and
    tokenizer step, as configured for the tiny policy) run on TOKENIZER_TASKS with a SmolLM2-like
    tokenizer: `tokenizer.json` and each prompt's ids and attention mask in `cases.json`."""
    import lerobot.processor.tokenizer_processor as tp
    from lerobot.processor import NewLineTaskProcessorStep, TokenizerProcessorStep
    from lerobot.lerobot_types import TransitionKey
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    raw, fast = smollm2_like_tokenizer()
    orig = tp.AutoTokenizer

    class _Auto:
        @staticmethod
        def from_pretrained(name, *a, **k):
            return fast

    tp.AutoTokenizer = _Auto
    try:
        with offline_vlm({TINY_NAME: TINY_VLM}):
            config = make_config()
        pre, _ = make_smolvla_pre_post_processors(config, dataset_stats=make_dataset_stats())
    finally:
        tp.AutoTokenizer = orig
    steps = [st for st in pre.steps if isinstance(st, (NewLineTaskProcessorStep, TokenizerProcessorStep))]
    if [type(st).__name__ for st in steps] != ["NewLineTaskProcessorStep", "TokenizerProcessorStep"]:
        raise RuntimeError(f"unexpected SmolVLA preprocessor steps: {steps}")
    cases = []
    for task in TOKENIZER_TASKS:
        tr = {TransitionKey.OBSERVATION: {"observation.state": torch.zeros(1, STATE_DIM)},
              TransitionKey.COMPLEMENTARY_DATA: {"task": [task]}}
        for st in steps:
            tr = st(tr)
        obs = tr[TransitionKey.OBSERVATION]
        ids = obs["observation.language.tokens"][0]
        mask = obs["observation.language.attention_mask"][0].bool()
        cases.append({"task": task, "tokens": ids.tolist(), "attention_mask": mask.tolist()})
    out.mkdir(parents=True, exist_ok=True)
    raw.save(str(out / "tokenizer.json"))
    cfg = steps[1].get_config()
    (out / "cases.json").write_text(json.dumps({
        "generator": "tests/reference/make_fixtures_smolvla.py --tokenizer-cases",
        "tokenizer_step": cfg, "cases": cases}, indent=1, ensure_ascii=False) + "\n")
    print(json.dumps({"cases": len(cases), "tokenizer_step": cfg}))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="tests/fixtures", type=Path)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--expert-layers", type=int, default=-1,
                    help="num_expert_layers; with it only the checkpoint, inputs, expected actions and loss "
                         "are written, to smolvla_tiny_expert<N>/")
    ap.add_argument("--self-attn-every", type=int, default=2, help="self_attn_every_n_layers")
    ap.add_argument("--image-special-tokens", action="store_true",
                    help="add_image_special_tokens = true; written like --expert-layers, to "
                         "smolvla_tiny_special/, with a tokenizer.json naming the two token ids")
    ap.add_argument("--tokenizer-cases", action="store_true",
                    help="only write smolvla_tokenizer/: LeRobot's SmolVLA prompt tokenisation of a few "
                         "tasks with a SmolLM2-like tokenizer")
    args = ap.parse_args()
    if args.tokenizer_cases:
        write_tokenizer_cases(args.out / "smolvla_tokenizer")
        return
    variant = args.expert_layers > 0 or args.image_special_tokens
    t0 = time.time()
    torch.set_num_threads(args.threads)

    import importlib.metadata as md

    import transformers
    from safetensors.torch import load_file, save_file

    from lerobot.policies.smolvla.modeling_smolvla import SmolVLAPolicy
    from lerobot.policies.smolvla.processor_smolvla import make_smolvla_pre_post_processors

    if args.image_special_tokens:
        tiny = args.out / "smolvla_tiny_special"
    elif variant:
        tiny = args.out / f"smolvla_tiny_expert{args.expert_layers}"
    else:
        tiny = args.out / "smolvla_tiny"
    ckpt = tiny / "checkpoint"
    if ckpt.exists():
        shutil.rmtree(ckpt)
    ckpt.mkdir(parents=True)

    torch.manual_seed(SEED_CONSTRUCT)
    with offline_vlm({TINY_NAME: TINY_VLM}):
        policy = SmolVLAPolicy(make_config(num_expert_layers=args.expert_layers,
                                           self_attn_every_n_layers=args.self_attn_every,
                                           image_special_tokens=args.image_special_tokens))
    counts = rerandomize_(policy, SEED_WEIGHTS)
    policy.eval()
    policy.save_pretrained(ckpt)
    vlm_config = policy.model.vlm_with_expert.config.to_dict()
    (ckpt / "vlm_config.json").write_text(json.dumps(vlm_config, indent=2, sort_keys=True) + "\n")
    sd = policy.state_dict()
    saved = load_file(str(ckpt / "model.safetensors"))
    if set(saved) != set(sd) or any(not torch.equal(saved[k], sd[k]) for k in sd):
        raise RuntimeError("save_pretrained changed the state dict")

    if args.image_special_tokens:
        write_special_tokenizer(ckpt / "tokenizer.json", policy)
    stats = make_dataset_stats()
    with offline_tokenizer_stub():
        pre, post = make_smolvla_pre_post_processors(policy.config, dataset_stats=stats)
    pre.save_pretrained(ckpt)
    post.save_pretrained(ckpt)

    inputs = make_inputs()
    batch = {k: v.clone() for k, v in inputs.items() if k.startswith("observation.")}
    with Capture(policy) as cap:
        actions = policy.predict_action_chunk(dict(batch), noise=inputs["noise"].clone())
    rec = cap.rec

    with offline_vlm({TINY_NAME: TINY_VLM}), contextlib.redirect_stdout(sys.stderr):
        reloaded = SmolVLAPolicy.from_pretrained(str(ckpt))
    policy.reset()
    reloaded.reset()
    reload_diff = float((reloaded.predict_action_chunk(dict(batch), noise=inputs["noise"].clone()) - actions).abs().max())
    del reloaded

    exp = {"actions": actions.contiguous(), "actions_padded": rec["actions_padded"].contiguous()}
    embs, pad, _att = rec["prefix"]
    exp["prefix_embs"] = embs.contiguous()
    exp["prefix_pad_masks"] = pad.to(torch.uint8)
    k0, v0 = rec["kv"]
    exp["prefix_k_layer0"], exp["prefix_v_layer0"] = k0.contiguous(), v0.contiguous()
    assert len(rec["steps"]) == 10
    for s, (_x_t, t, v) in enumerate(rec["steps"]):
        exp[f"time_step_{s}"] = t.contiguous()
        exp[f"velocity_step_{s}"] = v.contiguous()
    exp["suffix_embs_step_0"] = rec["suffix"][0].contiguous()

    x = inputs["noise"].clone()
    for s in range(10):
        x = x + (-1.0 / 10) * exp[f"velocity_step_{s}"]
    checks = {"euler_recompute_max_abs_diff": float((x - exp["actions_padded"]).abs().max()),
              "reload_from_pretrained_max_abs_diff": reload_diff,
              "actions_is_padded_slice": bool(torch.equal(exp["actions"], exp["actions_padded"][:, :, :ACTION_DIM]))}
    if checks["euler_recompute_max_abs_diff"] > 1e-6 or reload_diff != 0.0 or not checks["actions_is_padded_slice"]:
        raise RuntimeError(f"checks failed: {checks}")
    exp["train_loss"] = training_loss(policy, batch, inputs)
    for name, t in exp.items():
        if t.is_floating_point() and not torch.isfinite(t).all():
            raise RuntimeError(f"non-finite {name}")

    save_file({k: v.contiguous() for k, v in inputs.items()}, str(tiny / "inputs.safetensors"))
    if variant:
        keep = ["actions", "actions_padded", "train_loss"] + [f"velocity_step_{s}" for s in range(10)]
        save_file({k: exp[k] for k in keep}, str(tiny / "expected.safetensors"))
        (tiny / "meta.json").write_text(json.dumps({
            "generator": "tests/reference/make_fixtures_smolvla.py "
                         + ("--image-special-tokens" if args.image_special_tokens else
                            f"--expert-layers {args.expert_layers} --self-attn-every {args.self_attn_every}"),
            "versions": {"python": platform.python_version(), "lerobot": md.version("lerobot"),
                         "torch": torch.__version__, "transformers": transformers.__version__},
            "num_vlm_layers": NUM_VLM_LAYERS, "num_expert_layers": args.expert_layers,
            "self_attn_every_n_layers": args.self_attn_every,
            "add_image_special_tokens": args.image_special_tokens, "checks": checks,
            "stats": {"max_abs_actions": float(actions.abs().max()), "train_loss": float(exp["train_loss"])},
            "sha256": {str(p.relative_to(tiny)): sha256_file(p)
                       for p in [tiny / "inputs.safetensors", tiny / "expected.safetensors",
                                 ckpt / "model.safetensors"]},
        }, indent=2) + "\n")
        print(json.dumps({"checks": checks, "train_loss": float(exp["train_loss"])}))
        return
    save_file(exp, str(tiny / "expected.safetensors"))
    manifest = full_manifest(list(sd.keys()))
    (args.out / "smolvla_full_manifest.json").write_text(json.dumps(manifest, indent=1) + "\n")

    meta = {
        "generator": "tests/reference/make_fixtures_smolvla.py",
        "versions": {"python": platform.python_version(), "lerobot": md.version("lerobot"),
                     "torch": torch.__version__, "transformers": transformers.__version__, "numpy": np.__version__},
        "torch_num_threads": args.threads,
        "seeds": {"construct": SEED_CONSTRUCT, "weights": SEED_WEIGHTS, "inputs": SEED_INPUTS},
        "vlm_config": TINY_VLM,
        "num_vlm_layers": NUM_VLM_LAYERS,
        "init": INIT,
        "init_counts": counts,
        "camera_slot_order_in_prefix": CAMERAS,
        "valid_language_tokens_per_row": VALID_TOKENS,
        "n_valid_prefix_per_row": pad.sum(1).tolist(),
        "Np": int(embs.shape[1]),
        "checks": checks,
        "stats": {"max_abs_actions": float(actions.abs().max()), "mean_abs_actions": float(actions.abs().mean()),
                  "train_loss": float(exp["train_loss"])},
        "train": "SmolVLAPolicy.forward(batch + {action: train_action}, noise=train_noise, time=train_time)",
        "checkpoint_tensor_count": len(sd),
        "full_manifest_tensor_count": len(manifest),
        "full_manifest_param_count": sum(math.prod(m["shape"]) for m in manifest),
        "tensors": {k: {"shape": list(v.shape), "dtype": str(v.dtype).replace("torch.", "")} for k, v in exp.items()},
        "sha256": {str(p.relative_to(tiny)): sha256_file(p)
                   for p in [tiny / "inputs.safetensors", tiny / "expected.safetensors", ckpt / "model.safetensors"]},
    }
    (tiny / "meta.json").write_text(json.dumps(meta, indent=2) + "\n")

    # Real-time chunking through LeRobot's shared Euler loop (after everything above).
    rtc_tensors, rtc_cases = make_rtc_cases(policy, inputs, actions)
    save_file(rtc_tensors, str(tiny / "rtc.safetensors"))
    (tiny / "rtc.json").write_text(json.dumps({
        "generator": "tests/reference/make_fixtures_smolvla.py (make_fixtures.make_rtc_cases)",
        "function": "SmolVLAPolicy.predict_action_chunk(batch, noise=inputs.noise, inference_delay=d, "
                    "prev_chunk_left_over=caseN.prev_chunk_left_over, execution_horizon=E) with "
                    "config.rtc_config = RTCConfig(schedule, max_guidance_weight, execution_horizon=E)",
        "cases": rtc_cases,
    }, indent=2) + "\n")
    print(json.dumps({"stats": meta["stats"], "checks": checks, "Np": meta["Np"],
                      "manifest_count": len(manifest), "manifest_params": meta["full_manifest_param_count"],
                      "seconds": round(time.time() - t0, 1)}, indent=2))


if __name__ == "__main__":
    main()
