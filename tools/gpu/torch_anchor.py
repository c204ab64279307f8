#!/usr/bin/env python3
"""PyTorch side of `fantasyvln model bench` on a GPU: the same FantasyVLN-shaped call.

transformers' Qwen2.5-VL (sdpa attention) built from a config.json with random weights in bf16 on
the GPU; the prompt is the one `fantasyvln model bench` builds: TEXT text tokens, then IMAGES
images of IMAGE_SIDE pixels each as <|vision_start|> + image pads + <|vision_end|> + one text
token, then TEXT text tokens; one call is vision + prefill + greedy decoding of NEW_TOKENS tokens
(5 actions in FantasyVLN), so APS = NEW_TOKENS / call seconds. Prints one JSON object (medians
after one warm-up call) with the peak memory PyTorch allocated.

Usage (tools/gpu/check.sh runs it):
    python tools/gpu/torch_anchor.py --config tools/gpu/qwen25vl_7b/config.json \
        --images 23 --image-side 448 --text 1000 --new-tokens 5 --repeats 3
"""
import argparse
import json
import statistics
import time

import torch
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration

TEXT_KEYS = ["vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
             "num_key_value_heads", "max_position_embeddings", "rms_norm_eps", "rope_theta", "rope_scaling",
             "hidden_act"]
ID_KEYS = ["image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"]


def model_from(config_path, dtype, attn):
    raw = json.load(open(config_path))
    vision = dict(raw["vision_config"])
    vision["in_channels"] = vision.pop("in_chans", 3)
    cfg = Qwen2_5_VLConfig(text_config={k: raw[k] for k in TEXT_KEYS}, vision_config=vision,
                           tie_word_embeddings=raw["tie_word_embeddings"], **{k: raw[k] for k in ID_KEYS})
    model = Qwen2_5_VLForConditionalGeneration._from_config(cfg, attn_implementation=attn, dtype=dtype)
    return model.eval(), raw


def prompt(raw, images, side, text, gen):
    patch, merge, tp = raw["vision_config"]["patch_size"], raw["vision_config"]["spatial_merge_size"], \
        raw["vision_config"]["temporal_patch_size"]
    g = side // patch
    pads = (g // merge) ** 2
    special = {raw[k] for k in ID_KEYS}

    def words(n):
        x = torch.randint(0, 150000, (n,), generator=gen)
        return [int(t) if int(t) not in special else 0 for t in x]

    ids = words(text)
    for _ in range(images):
        ids += [raw["vision_start_token_id"]] + [raw["image_token_id"]] * pads + [raw["vision_end_token_id"]]
        ids += words(1)
    ids += words(text)
    dim = 3 * tp * patch * patch
    pixels = torch.rand((images * g * g, dim), generator=gen) * 3.9 - 1.8
    grid = torch.tensor([[1, g, g]] * images)
    return torch.tensor([ids]), pixels, grid


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--images", type=int, default=23)
    ap.add_argument("--image-side", type=int, default=448)
    ap.add_argument("--text", type=int, default=1000)
    ap.add_argument("--new-tokens", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--dtype", default="bf16", choices=["bf16", "f32"])
    ap.add_argument("--attn", default="sdpa")
    args = ap.parse_args()
    torch.manual_seed(0)
    dev = torch.device(args.device)
    dtype = {"bf16": torch.bfloat16, "f32": torch.float32}[args.dtype]
    t0 = time.perf_counter()
    with dev:
        model, raw = model_from(args.config, dtype, args.attn)
    init_s = time.perf_counter() - t0
    gen = torch.Generator().manual_seed(7)
    ids, pixels, grid = prompt(raw, args.images, args.image_side, args.text, gen)
    ids, pixels, grid = ids.to(dev), pixels.to(dev, dtype), grid.to(dev)
    sync = torch.cuda.synchronize if dev.type == "cuda" else (lambda: None)
    prefill, call = [], []
    with torch.inference_mode():
        for i in range(1 + args.repeats):
            sync()
            t = time.perf_counter()
            model(input_ids=ids, pixel_values=pixels, image_grid_thw=grid, logits_to_keep=1, use_cache=False)
            sync()
            p = time.perf_counter() - t
            t = time.perf_counter()
            out = model.generate(input_ids=ids, pixel_values=pixels, image_grid_thw=grid, do_sample=False,
                                 max_new_tokens=args.new_tokens, min_new_tokens=args.new_tokens)
            sync()
            c = time.perf_counter() - t
            assert out.shape[1] == ids.shape[1] + args.new_tokens
            if i > 0:
                prefill.append(p * 1e3)
                call.append(c * 1e3)
    ms = statistics.median(call)
    print(json.dumps({
        "stack": f"torch {torch.__version__}, transformers, {args.attn}", "device": args.device,
        "gpu": torch.cuda.get_device_name(dev) if dev.type == "cuda" else None, "dtype": args.dtype,
        "prompt_tokens": ids.shape[1], "images": args.images, "image_side": args.image_side,
        "init_s": init_s, "prefill_ms": statistics.median(prefill), "generate_ms": ms,
        "new_tokens": args.new_tokens, "aps": args.new_tokens / (ms / 1e3),
        "peak_mem_mib": torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None,
    }))


if __name__ == "__main__":
    main()
