#!/usr/bin/env python3
"""PyTorch side of `fantasyvln train bench`: the same training step on the same shapes.

transformers' Qwen2.5-VL with its default attention (sdpa), random weights, the vocabulary grown
by the 4112 FantasyVLN tokens (PEFT `trainable_token_indices` on embed_tokens and lm_head), LoRA
r32/a64 on every language-model linear layer, AdamW (lr 1e-4, weight decay 0.1), global-norm
clipping at 1.0, f32, loss on the last A next-token predictions of each of B random sequences of
L tokens. Prints one JSON object like `fantasyvln train bench --json` (median step after 2
warm-up steps).

Usage:
    python tools/train_bench/bench_torch.py --config crates/umcot/src/presets/tiny.json \
        --vocab 1028 --seq 330 --batch 8 --answer 12 --threads 2
(`--vocab` overrides the config's vocabulary size: the tiny preset's comes from its built-in
tokenizer, whose size `fantasyvln train bench --preset tiny --json` reports as `base_vocab`.)
"""
import argparse
import json
import statistics
import time

import torch
from peft import LoraConfig, get_peft_model
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

NEW_ROWS = 4112
TEXT_KEYS = ["vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
             "num_key_value_heads", "max_position_embeddings", "rms_norm_eps", "rope_theta", "rope_scaling",
             "hidden_act"]
ID_KEYS = ["image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"]


def build(config_path, vocab, attn, dtype=torch.float32):
    raw = json.load(open(config_path))
    if vocab is not None:
        # Only the sizes matter for speed: the placeholders move to the vocabulary's end.
        raw["vocab_size"] = vocab
        for i, k in enumerate(ID_KEYS):
            raw[k] = vocab - len(ID_KEYS) + i
    vc = dict(raw["vision_config"])
    vc["in_channels"] = vc.pop("in_chans", 3)
    tc = {k: raw[k] for k in TEXT_KEYS}
    ids = {k: raw[k] for k in ID_KEYS}
    cfg = Qwen2_5_VLConfig(text_config=tc, vision_config=vc, tie_word_embeddings=raw["tie_word_embeddings"], **ids)
    model = Qwen2_5_VLForConditionalGeneration._from_config(cfg, attn_implementation=attn, dtype=dtype)
    base = raw["vocab_size"]
    model.resize_token_embeddings(base + NEW_ROWS)
    new = list(range(base, base + NEW_ROWS))
    lora = LoraConfig(
        r=32, lora_alpha=64, lora_dropout=0.0,
        target_modules=r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)",
        trainable_token_indices={"embed_tokens": new, "lm_head": new},
    )
    return get_peft_model(model, lora), base, ids


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--vocab", type=int)
    ap.add_argument("--seq", type=int, default=330)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--answer", type=int, default=12)
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--attn", default="sdpa", help="sdpa (transformers' default) or eager")
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:N] (the GPU anchor of tools/gpu/check.sh)")
    ap.add_argument("--dtype", default="f32", choices=["f32", "bf16"],
                    help="weights and activations (PEFT keeps the adapters in f32)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    dev = torch.device(args.device)
    dtype = {"f32": torch.float32, "bf16": torch.bfloat16}[args.dtype]
    with dev:  # parameters made on the device (a 7B model in f32 on the host is slow)
        model, base, ids = build(args.config, args.vocab, args.attn, dtype)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    model.train()
    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=1e-4, weight_decay=0.1)
    b, l, a = args.batch, args.seq, args.answer
    gen = torch.Generator().manual_seed(0)
    rows = base + NEW_ROWS
    x = torch.randint(0, rows, (b, l), generator=gen)
    for k in ("image_token_id", "video_token_id"):
        x[x == ids[k]] = 0
    x = x.to(dev)
    targets = x[:, l - a:]
    times, losses = [], []
    for step in range(2 + args.steps):
        t0 = time.perf_counter()
        logits = model(input_ids=x, logits_to_keep=a + 1, use_cache=False).logits[:, :-1]
        loss = torch.nn.functional.cross_entropy(logits.float().reshape(-1, logits.shape[-1]), targets.reshape(-1))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        losses.append(loss.item())
        sync()
        if step >= 2:
            times.append((time.perf_counter() - t0) * 1e3)
    ms = statistics.median(times)
    print(json.dumps({
        "stack": f"torch {torch.__version__}, {args.attn}", "seq": l, "batch": b, "answer": a,
        "threads": torch.get_num_threads(), "step_ms": ms, "step_ms_min": min(times), "step_ms_max": max(times),
        "tokens_per_s": b * l / (ms / 1e3), "samples_per_s": b / (ms / 1e3),
        "trainable_params": sum(p.numel() for p in params), "first_loss": losses[0], "last_loss": losses[-1],
        "device": args.device, "dtype": args.dtype,
        "peak_mem_mib": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
    }))


if __name__ == "__main__":
    main()
