#!/usr/bin/env python3
"""PEFT round trip between fantasyvln and transformers + peft, on the tiny fixture model.

Direction 1 (fantasyvln -> peft): loads the tiny Qwen2.5-VL in transformers, grows its token
matrices to the rows the adapter's `trainable_token_indices` need, loads the adapter that
fantasyvln saved (`--from-fantasyvln DIR`: adapter_config.json, adapter_model.safetensors and
logits.safetensors with `input_ids` and fantasyvln's `logits`) with `PeftModel.from_pretrained`,
and compares the logits.

Direction 2 (peft -> fantasyvln): builds a LoRA adapter with peft itself (same targets, random
non-zero factors and new token rows, fixed seed), saves it with `save_pretrained` into
`--to-fantasyvln DIR` together with logits.safetensors (`input_ids`, `logits`), which the Rust
test `lora_peft::peft_saved_adapter_gives_the_same_logits` loads and compares.

Usage (from the repository root):
    python -m venv .venv-peft && .venv-peft/bin/pip install -r tools/peft_roundtrip/requirements.txt
    cargo test -p qwen25vl --test lora_peft -- --ignored export_fantasyvln_adapter
    .venv-peft/bin/python tools/peft_roundtrip/roundtrip.py \
        --model-dir fixtures/qwen25vl_tiny \
        --from-fantasyvln tools/peft_roundtrip/fixture/from_fantasyvln \
        --to-fantasyvln tools/peft_roundtrip/fixture/from_peft
Exit status 0 only when direction 1 agrees within --tol (max |logits difference|).
"""

import argparse
import json
import os
import sys

import torch
from safetensors.torch import load_file, save_file
from transformers import Qwen2_5_VLForConditionalGeneration
from peft import LoraConfig, PeftModel, get_peft_model


def load_base(model_dir, rows):
    model = Qwen2_5_VLForConditionalGeneration.from_pretrained(
        model_dir, torch_dtype=torch.float32, attn_implementation="eager"
    )
    model.eval()
    if rows is not None and rows != model.get_input_embeddings().weight.shape[0]:
        # The added rows are all trainable tokens, so their initial values do not matter: the
        # adapter overwrites them.
        model.resize_token_embeddings(rows, mean_resizing=False)
    return model


def logits_of(model, input_ids):
    ids = input_ids.to(torch.long)
    # Text-only input: M-RoPE positions are 0..L-1 on all three axes.
    pos = torch.arange(ids.shape[1]).view(1, 1, -1).expand(3, ids.shape[0], -1)
    mm = torch.zeros_like(ids)
    with torch.no_grad():
        out = model(input_ids=ids, position_ids=pos, mm_token_type_ids=mm)
    return out.logits.float()


def rows_needed(cfg):
    tti = cfg.get("trainable_token_indices") or {}
    if isinstance(tti, list):
        tti = {"embed_tokens": tti}
    m = [max(v) + 1 for v in tti.values() if v]
    return max(m) if m else None


def direction1(args):
    d = args.from_fantasyvln
    with open(os.path.join(d, "adapter_config.json")) as f:
        cfg = json.load(f)
    ref = load_file(os.path.join(d, "logits.safetensors"))
    model = load_base(args.model_dir, rows_needed(cfg))
    model = PeftModel.from_pretrained(model, d)
    model.eval()
    got = logits_of(model, ref["input_ids"])
    want = ref["logits"]
    diff = (got - want).abs().max().item()
    base = load_base(args.model_dir, rows_needed(cfg))
    base_diff = (logits_of(base, ref["input_ids"]) - want).abs().max().item()
    print(f"fantasyvln -> peft: max |logits diff| = {diff:.3e} (tol {args.tol:g}); "
          f"without the adapter it would be {base_diff:.3e}")
    return diff <= args.tol and base_diff > 100 * args.tol


def direction2(args):
    torch.manual_seed(args.seed)
    n_base, n_new = args.first_new_id, args.new_tokens
    rows = n_base + n_new
    model = load_base(args.model_dir, rows)
    idx = list(range(n_base, rows))
    cfg = LoraConfig(
        r=args.rank,
        lora_alpha=args.alpha,
        lora_dropout=0.0,
        target_modules=r"^(?:model\.language_model|model)\.layers\.\d+\.(?:self_attn|mlp)\.(?:q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)$",
        trainable_token_indices={"embed_tokens": idx, "lm_head": idx},
        task_type="CAUSAL_LM",
    )
    model = get_peft_model(model, cfg)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.requires_grad:
                p.copy_(torch.randn_like(p) * (0.05 if "lora_" in name else 0.5))
    model.eval()
    g = torch.Generator().manual_seed(args.seed + 1)
    ids = torch.randint(0, n_base - 16, (1, 24), generator=g)
    ids[0, 5:5 + min(n_new, 10)] = torch.arange(n_base, n_base + min(n_new, 10))
    ids[0, -3:] = torch.tensor([rows - 1, n_base, rows - 2])
    logits = logits_of(model, ids)
    os.makedirs(args.to_fantasyvln, exist_ok=True)
    model.save_pretrained(args.to_fantasyvln)
    card = os.path.join(args.to_fantasyvln, "README.md")
    if os.path.exists(card):
        os.remove(card)  # peft's generated model card; not part of the fixture
    save_file({"input_ids": ids.to(torch.int64).contiguous(), "logits": logits.contiguous()},
              os.path.join(args.to_fantasyvln, "logits.safetensors"))
    keys = sorted(load_file(os.path.join(args.to_fantasyvln, "adapter_model.safetensors")).keys())
    print(f"peft -> fantasyvln: saved {len(keys)} tensors to {args.to_fantasyvln}, e.g. {keys[0]}, {keys[-1]}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model-dir", required=True)
    ap.add_argument("--from-fantasyvln")
    ap.add_argument("--to-fantasyvln")
    ap.add_argument("--tol", type=float, default=1e-4)
    ap.add_argument("--seed", type=int, default=1234)
    ap.add_argument("--rank", type=int, default=4)
    ap.add_argument("--alpha", type=float, default=8.0)
    ap.add_argument("--first-new-id", type=int, default=600)
    ap.add_argument("--new-tokens", type=int, default=15)
    args = ap.parse_args()
    ok = True
    if args.from_fantasyvln:
        ok = direction1(args)
    if args.to_fantasyvln:
        direction2(args)
    print("PASS" if ok else "FAIL")
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
