#!/usr/bin/env python3
"""PyTorch (transformers, sdpa attention by default) side of the qwen25vl CPU benchmark.

Same shape as `fantasyvln model bench --config DIR --random-init`: 60 text tokens, N images of
224x224 each as <|vision_start|> + 64 <|image_pad|> + <|vision_end|> + one text token, 60 text
tokens; random weights; prints vision encode, prefill (vision + LM, last-position logits) and
greedy generation of 5 tokens, each the median of 3 runs.

Usage: python bench_torch.py --config fixtures/bench_small/config.json --threads 2 [--attn sdpa|eager]
"""
import argparse
import json
import statistics
import time

import torch
from transformers import Qwen2_5_VLConfig, Qwen2_5_VLForConditionalGeneration


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--images", type=int, default=23)
    ap.add_argument("--image-side", type=int, default=224)
    ap.add_argument("--text", type=int, default=60)
    ap.add_argument("--new-tokens", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--attn", default="sdpa", choices=["sdpa", "eager"],
                    help="transformers' attention implementation (sdpa: its default)")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    raw = json.load(open(args.config))
    vc = dict(raw["vision_config"])
    vc["in_channels"] = vc.pop("in_chans", 3)
    text_keys = ["vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                 "num_key_value_heads", "max_position_embeddings", "rms_norm_eps", "rope_theta", "rope_scaling",
                 "hidden_act"]
    tc = {k: raw[k] for k in text_keys}
    ids = {k: raw[k] for k in ["image_token_id", "video_token_id", "vision_start_token_id", "vision_end_token_id"]}
    cfg = Qwen2_5_VLConfig(text_config=tc, vision_config=vc, tie_word_embeddings=raw["tie_word_embeddings"], **ids)
    model = Qwen2_5_VLForConditionalGeneration._from_config(cfg, attn_implementation=args.attn, dtype=torch.float32)
    model.eval()

    g = args.image_side // 14
    n_tok = g * g // 4
    gen = torch.Generator().manual_seed(7)
    hi = min(ids["vision_start_token_id"], ids["image_token_id"])
    def text(n):
        return torch.randint(0, hi, (n,), generator=gen).tolist()
    seq = text(args.text)
    for _ in range(args.images):
        seq += [ids["vision_start_token_id"]] + [ids["image_token_id"]] * n_tok + [ids["vision_end_token_id"]] + text(1)
    seq += text(args.text)
    input_ids = torch.tensor([seq])
    mm = (input_ids == ids["image_token_id"]).long()
    grid = torch.tensor([[1, g, g]] * args.images)
    pv = torch.rand(args.images * g * g, 3 * 2 * 14 * 14, generator=gen) * 3.9 - 1.8

    def timed(fn):
        out = []
        for _ in range(args.repeats):
            t = time.perf_counter()
            fn()
            out.append((time.perf_counter() - t) * 1e3)
        return statistics.median(out)

    with torch.inference_mode():
        vision = timed(lambda: model.model.get_image_features(pixel_values=pv, image_grid_thw=grid))
        prefill = timed(lambda: model(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid, mm_token_type_ids=mm,
                                      logits_to_keep=1, use_cache=True))
        generate = timed(lambda: model.generate(input_ids=input_ids, pixel_values=pv, image_grid_thw=grid,
                                                mm_token_type_ids=mm, max_new_tokens=args.new_tokens, min_new_tokens=args.new_tokens,
                                                do_sample=False, eos_token_id=None, pad_token_id=0))
    print(f"threads            {torch.get_num_threads()} (attention {args.attn})")
    print(f"prompt tokens      {len(seq)}")
    print(f"vision encode      {vision:.1f} ms for {args.images} images ({vision / args.images:.1f} ms/image)")
    print(f"prefill            {prefill:.1f} ms (vision + LM, last-position logits)")
    print(f"generate {args.new_tokens} tokens  {generate:.1f} ms (vision + prefill + decode)")


if __name__ == "__main__":
    main()
