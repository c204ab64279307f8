#!/usr/bin/env python3
"""Builds a tiny random Qwen2.5-VL checkpoint and its reference outputs with transformers.

Writes the same files as fixtures/qwen25vl_tiny: config.json (hub flat layout),
config.transformers5.json, model.safetensors (hub key names), image0.png, ..., expected.safetensors
(input_ids, pixel_values, pixel_values_pil, image_grid_thw, position_ids, image_embeds, logits,
generated_ids) and meta.json.

Usage: python make_fixture.py --preset tiny_multi --out DIR
Dev tool only (pinned in requirements.txt); the Rust tests never need Python.
"""
import argparse
import json
import os

import numpy as np
import torch
from PIL import Image
from safetensors.torch import save_file
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration
from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

PRESETS = {
    # 2 images, one of them with a padded empty window column (merged 5x8 in 4x4 windows),
    # GQA 6/2, mrope [2,2,4], two full-attention blocks, tied lm_head.
    "tiny_multi": dict(
        text=dict(vocab_size=300, hidden_size=96, intermediate_size=128, num_hidden_layers=3,
                  num_attention_heads=6, num_key_value_heads=2, mrope_section=[2, 2, 4]),
        vision=dict(depth=4, hidden_size=48, intermediate_size=80, num_heads=3, window_size=112,
                    fullatt_block_indexes=[1, 3], tokens_per_second=2),
        tie=True,
        images=[(150, 230), (56, 112)],
        seed=11,
    ),
    # 1 elongated image, 2x2-merged windows (window 56), mrope [4,2,2], untied lm_head.
    "tiny_window56": dict(
        text=dict(vocab_size=320, hidden_size=64, intermediate_size=96, num_hidden_layers=2,
                  num_attention_heads=4, num_key_value_heads=1, mrope_section=[4, 2, 2]),
        vision=dict(depth=3, hidden_size=32, intermediate_size=48, num_heads=2, window_size=56,
                    fullatt_block_indexes=[0, 2], tokens_per_second=2),
        tie=False,
        images=[(200, 150)],
        seed=12,
    ),
    # 3 images of different sizes (one elongated), MHA (no GQA), mrope [3,3,2], three
    # full-attention blocks out of five, untied lm_head.
    "tiny_three": dict(
        text=dict(vocab_size=400, hidden_size=64, intermediate_size=112, num_hidden_layers=2,
                  num_attention_heads=4, num_key_value_heads=4, mrope_section=[3, 3, 2]),
        vision=dict(depth=5, hidden_size=32, intermediate_size=64, num_heads=2, window_size=112,
                    fullatt_block_indexes=[0, 2, 4], tokens_per_second=2),
        tie=False,
        images=[(56, 200), (84, 84), (150, 90)],
        seed=13,
    ),
}


def make_image(h, w, rng):
    yy, xx = np.mgrid[0:h, 0:w]
    base = np.stack([
        127 + 100 * np.sin(xx / (3 + rng.random() * 9)),
        127 + 100 * np.cos(yy / (3 + rng.random() * 9)),
        127 + 100 * np.sin((xx + yy) / (5 + rng.random() * 9)),
    ], axis=-1)
    noise = rng.normal(0, 25, size=(h, w, 3))
    return Image.fromarray(np.clip(base + noise, 0, 255).astype(np.uint8), "RGB")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--preset", choices=sorted(PRESETS), required=True)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    p = PRESETS[args.preset]
    torch.manual_seed(p["seed"])
    rng = np.random.default_rng(p["seed"])
    os.makedirs(args.out, exist_ok=True)
    t, v = p["text"], p["vision"]
    vocab = t["vocab_size"]
    ids = dict(image_token_id=vocab - 4, video_token_id=vocab - 3,
               vision_start_token_id=vocab - 2, vision_end_token_id=vocab - 1)
    cfg = Qwen2_5_VLConfig(
        text_config=dict(vocab_size=vocab, hidden_size=t["hidden_size"], intermediate_size=t["intermediate_size"],
                         num_hidden_layers=t["num_hidden_layers"], num_attention_heads=t["num_attention_heads"],
                         num_key_value_heads=t["num_key_value_heads"], max_position_embeddings=4096,
                         rms_norm_eps=1e-6, rope_theta=1e6, tie_word_embeddings=p["tie"], hidden_act="silu",
                         rope_scaling={"type": "mrope", "mrope_section": t["mrope_section"]},
                         bos_token_id=0, eos_token_id=1),
        vision_config=dict(depth=v["depth"], hidden_size=v["hidden_size"], intermediate_size=v["intermediate_size"],
                           num_heads=v["num_heads"], out_hidden_size=t["hidden_size"], patch_size=14,
                           spatial_merge_size=2, temporal_patch_size=2, window_size=v["window_size"],
                           fullatt_block_indexes=v["fullatt_block_indexes"],
                           tokens_per_second=v["tokens_per_second"], hidden_act="silu", in_channels=3),
        tie_word_embeddings=p["tie"], **ids)
    model = Qwen2_5_VLForConditionalGeneration._from_config(cfg, attn_implementation="eager", dtype=torch.float32)
    # Random init with visible scale (the default init makes tiny models nearly constant).
    with torch.no_grad():
        for name, prm in model.named_parameters():
            if name.endswith("norm.weight") or "norm1" in name or "norm2" in name or "ln_q" in name:
                prm.copy_(1.0 + 0.1 * torch.randn_like(prm))
            elif name.endswith(".bias"):
                prm.copy_(0.05 * torch.randn_like(prm))
            else:
                prm.copy_(torch.randn_like(prm) * (1.0 / prm.shape[-1] ** 0.5))
        if p["tie"]:
            model.tie_weights()
    model.eval()

    proc = Qwen2VLImageProcessorPil(min_pixels=3136, max_pixels=1003520, patch_size=14, temporal_patch_size=2,
                                    merge_size=2)
    images = [make_image(h, w, rng) for (h, w) in p["images"]]
    for i, im in enumerate(images):
        im.save(os.path.join(args.out, f"image{i}.png"))
    out = proc(images=images, return_tensors="pt")
    pixel_values = out["pixel_values"].to(torch.float32)
    grid = out["image_grid_thw"]

    seq = list(rng.integers(2, vocab - 8, size=5))
    for g in grid.tolist():
        n = g[0] * g[1] * g[2] // 4
        seq += [ids["vision_start_token_id"]] + [ids["image_token_id"]] * n + [ids["vision_end_token_id"]]
        seq += list(rng.integers(2, vocab - 8, size=3))
    seq += list(rng.integers(2, vocab - 8, size=4))
    input_ids = torch.tensor([seq], dtype=torch.long)
    mm = (input_ids == ids["image_token_id"]).long()

    with torch.no_grad():
        position_ids, rope_deltas = model.model.get_rope_index(input_ids, mm_token_type_ids=mm, image_grid_thw=grid)
        feats = model.model.get_image_features(pixel_values=pixel_values, image_grid_thw=grid)
        emb = feats.pooler_output if hasattr(feats, "pooler_output") else feats
        image_embeds = torch.cat(list(emb), 0) if isinstance(emb, (list, tuple)) else emb
        logits = model(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid,
                       mm_token_type_ids=mm, position_ids=position_ids).logits
        gen = model.generate(input_ids=input_ids, pixel_values=pixel_values, image_grid_thw=grid,
                             mm_token_type_ids=mm, max_new_tokens=6, do_sample=False, eos_token_id=None,
                             pad_token_id=0)

    expected = {
        # pixel_values would equal pixel_values_pil (no torchvision backend here): stored once to keep
        # the fixture small; the Rust check falls back to pixel_values_pil.
        "input_ids": input_ids, "pixel_values_pil": pixel_values,
        "image_grid_thw": grid.to(torch.long), "position_ids": position_ids.to(torch.long),
        "image_embeds": image_embeds.to(torch.float32).contiguous(), "logits": logits.to(torch.float32).contiguous(),
        "generated_ids": gen.to(torch.long),
    }
    save_file({k: x.contiguous() for k, x in expected.items()}, os.path.join(args.out, "expected.safetensors"))

    # Weights under the hub on-disk names.
    sd = {}
    for k, x in model.state_dict().items():
        if p["tie"] and k == "lm_head.weight":
            continue
        if k.startswith("model.visual."):
            k = "visual." + k[len("model.visual."):]
        elif k.startswith("model.language_model."):
            k = "model." + k[len("model.language_model."):]
        sd[k] = x.detach().contiguous().clone()
    save_file(sd, os.path.join(args.out, "model.safetensors"), metadata={"format": "pt"})

    hub = {
        "architectures": ["Qwen2_5_VLForConditionalGeneration"], "model_type": "qwen2_5_vl",
        "attention_dropout": 0.0, "hidden_act": "silu", "hidden_size": t["hidden_size"],
        "intermediate_size": t["intermediate_size"], "num_hidden_layers": t["num_hidden_layers"],
        "num_attention_heads": t["num_attention_heads"], "num_key_value_heads": t["num_key_value_heads"],
        "max_position_embeddings": 4096, "rms_norm_eps": 1e-6, "rope_theta": 1e6,
        "rope_scaling": {"type": "mrope", "mrope_section": t["mrope_section"]}, "vocab_size": vocab,
        "tie_word_embeddings": p["tie"], "use_cache": True, "use_sliding_window": False, **ids,
        "torch_dtype": "float32",
        "vision_config": {"depth": v["depth"], "hidden_act": "silu", "hidden_size": v["hidden_size"],
                          "intermediate_size": v["intermediate_size"], "num_heads": v["num_heads"], "in_chans": 3,
                          "out_hidden_size": t["hidden_size"], "patch_size": 14, "spatial_merge_size": 2,
                          "spatial_patch_size": 14, "temporal_patch_size": 2, "window_size": v["window_size"],
                          "fullatt_block_indexes": v["fullatt_block_indexes"],
                          "tokens_per_second": v["tokens_per_second"]},
    }
    with open(os.path.join(args.out, "config.json"), "w") as f:
        json.dump(hub, f, indent=1)
    cfg.to_json_file(os.path.join(args.out, "config.transformers5.json"))
    meta = {
        "preset": args.preset,
        "image_processor": {"min_pixels": 3136, "max_pixels": 1003520, "patch_size": 14, "temporal_patch_size": 2,
                            "merge_size": 2},
        "image_sizes_hw": [list(s) for s in p["images"]],
        "greedy_new_tokens": gen[0, input_ids.shape[1]:].tolist(),
        "note": "only pixel_values_pil is stored (= pixel_values here): the PIL processor (Qwen2VLImageProcessorPil); "
                "logits/image_embeds/generated_ids computed from it with explicit M-RoPE position_ids.",
    }
    with open(os.path.join(args.out, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print("wrote", args.out, "grid", grid.tolist(), "tokens", len(seq))


if __name__ == "__main__":
    main()
