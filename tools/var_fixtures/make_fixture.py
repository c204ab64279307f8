#!/usr/bin/env python3
"""Builds a VAR parity fixture with the reference PyTorch implementation.

Imports the modules of a user's checkout of FoundationVision/VAR (``--var-repo``), builds a
small random VQVAE + VAR with the requested shapes and seeds, and writes the same file set as
``fixtures/var/``: ``vqvae.pth``, ``var.pth`` (plain state dicts), ``input.png``,
``expected.safetensors`` (input, f, idx_scale1..K, fhat_scale4, fhat_all, rec_scale4, rec_all,
var_logits_class<c>, var_greedy_cfg<g>_class<c>) and ``meta.json``.

Examples (the committed fixtures; each meta.json records its command line as `made_by`):
    python tools/var_fixtures/make_fixture.py --var-repo /tmp/VAR --out crates/var/tests/fixtures/tiny_b \
        --vocab 128 --z 16 --ch 32 --ch-mult 1,1,2 --res-blocks 1 --share-quant-resi 3 \
        --patch-nums 1,2,3,4,6,8,11,16 --depth 2 --width 64 --heads 2 --classes 5 \
        --class-label 2 --cfg 2.0 --seed-vae 11 --seed-var 12
    python tools/var_fixtures/make_fixture.py --var-repo /tmp/VAR --out crates/var/tests/fixtures/tiny_c \
        --vocab 64 --z 8 --ch 32 --ch-mult 1,1,2,2 --res-blocks 1 --share-quant-resi 4 \
        --patch-nums 1,2,3,4,5,6,8 --depth 3 --width 48 --heads 3 --classes 4 \
        --class-label 1 --cfg 3.0 --seed-vae 21 --seed-var 22
"""
import argparse
import json
import os
import sys

import numpy as np
import torch
from PIL import Image


def ints(s):
    return tuple(int(x) for x in s.split(",") if x)


def synthetic_image(seed, size=256):
    """Smooth colour gradients, a rectangle of another gradient, and pixel noise."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32) / (size - 1)
    a = rng.uniform(0, 2 * np.pi, 3)
    img = np.stack([0.5 + 0.5 * np.sin(3 * xx + 2 * yy + a[c]) for c in range(3)], -1)
    x0, y0 = rng.integers(size // 4, size // 2, 2)
    x1, y1 = rng.integers(3 * size // 4, size, 2)
    b = rng.uniform(0, 2 * np.pi, 3)
    rect = np.stack([0.5 + 0.5 * np.cos(5 * yy - 4 * xx + b[c]) for c in range(3)], -1)
    img[y0:y1, x0:x1] = rect[y0:y1, x0:x1]
    img = img + rng.normal(0, 0.06, img.shape)
    return (np.clip(img, 0, 1) * 255).round().astype(np.uint8)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--var-repo", required=True, help="checkout of FoundationVision/VAR")
    ap.add_argument("--out", required=True)
    ap.add_argument("--vocab", type=int, default=512)
    ap.add_argument("--z", type=int, default=32)
    ap.add_argument("--ch", type=int, default=32)
    ap.add_argument("--ch-mult", type=ints, default=(1, 1, 2, 2, 4))
    ap.add_argument("--res-blocks", type=int, default=2)
    ap.add_argument("--share-quant-resi", type=int, default=4)
    ap.add_argument("--patch-nums", type=ints, default=(1, 2, 3, 4, 5, 6, 8, 10, 13, 16))
    ap.add_argument("--depth", type=int, default=2)
    ap.add_argument("--width", type=int, default=128)
    ap.add_argument("--heads", type=int, default=2)
    ap.add_argument("--classes", type=int, default=10)
    ap.add_argument("--class-label", type=int, default=3)
    ap.add_argument("--cfg", type=float, default=1.5)
    ap.add_argument("--seed-vae", type=int, default=6)
    ap.add_argument("--seed-var", type=int, default=120)
    args = ap.parse_args()

    sys.path.insert(0, os.path.abspath(args.var_repo))
    from models.basic_vae import Decoder, Encoder  # noqa: E402
    from models.var import VAR  # noqa: E402
    from models.vqvae import VQVAE  # noqa: E402
    from safetensors.torch import save_file  # noqa: E402

    torch.set_grad_enabled(False)
    torch.manual_seed(args.seed_vae)
    vae = VQVAE(vocab_size=args.vocab, z_channels=args.z, ch=args.ch, test_mode=True,
                share_quant_resi=args.share_quant_resi, v_patch_nums=args.patch_nums)
    ddconfig = dict(dropout=0.0, ch=args.ch, z_channels=args.z, in_channels=3, ch_mult=args.ch_mult,
                    num_res_blocks=args.res_blocks, using_sa=True, using_mid_sa=True)
    if tuple(args.ch_mult) != (1, 1, 2, 2, 4) or args.res_blocks != 2:
        # The reference VQVAE hard-codes the vq-f16 ddconfig; other widths use the same classes.
        vae.encoder = Encoder(double_z=False, **ddconfig)
        vae.decoder = Decoder(**ddconfig)
    with torch.no_grad():
        vae.quantize.embedding.weight.normal_().mul_(0.5)
        # Randomise norms so that affine parameters are exercised.
        for m in vae.modules():
            if isinstance(m, torch.nn.GroupNorm):
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    vae.eval()
    img = synthetic_image(args.seed_vae, args.patch_nums[-1] * 2 ** (len(args.ch_mult) - 1))
    inp = torch.from_numpy(img).permute(2, 0, 1).float().div(255).unsqueeze(0).mul(2).sub(1)

    torch.manual_seed(args.seed_var)
    var = VAR(vae_local=vae, num_classes=args.classes, depth=args.depth, embed_dim=args.width,
              num_heads=args.heads, norm_eps=1e-6, shared_aln=False, cond_drop_rate=0.0,
              attn_l2_norm=True, patch_nums=args.patch_nums, flash_if_available=False,
              fused_if_available=False)
    with torch.no_grad():
        for b in var.blocks:
            b.attn.scale_mul_1H11.uniform_(0.5, 3.0)
            b.attn.q_bias.normal_(0, 0.1)
            b.attn.v_bias.normal_(0, 0.1)
    var.eval()

    f = vae.quant_conv(vae.encoder(inp))
    idx = vae.quantize.f_to_idxBl_or_fhat(f, to_fhat=False)
    fhats = vae.quantize.f_to_idxBl_or_fhat(f, to_fhat=True)
    c = args.class_label
    label = torch.tensor([c])
    logits = var(label, vae.quantize.idxBl_to_var_input(idx))
    gen = var.autoregressive_infer_cfg(B=1, label_B=c, g_seed=0, cfg=args.cfg, top_k=1, top_p=0.0, more_smooth=False)
    k4 = min(4, len(args.patch_nums)) - 1
    g = str(args.cfg).replace(".", "p")
    expected = {
        "input": inp,
        "f": f,
        "fhat_scale4": fhats[k4],
        "fhat_all": fhats[-1],
        "rec_scale4": vae.fhat_to_img(fhats[k4]),
        "rec_all": vae.fhat_to_img(fhats[-1]),
        f"var_logits_class{c}": logits,
        f"var_greedy_cfg{g}_class{c}": gen,
    }
    for si, t in enumerate(idx):
        expected[f"idx_scale{si + 1}"] = t
    os.makedirs(args.out, exist_ok=True)
    save_file({k: v.contiguous() for k, v in expected.items()}, os.path.join(args.out, "expected.safetensors"))
    torch.save(vae.state_dict(), os.path.join(args.out, "vqvae.pth"))
    torch.save(var.state_dict(), os.path.join(args.out, "var.pth"))
    Image.fromarray(img).save(os.path.join(args.out, "input.png"))
    meta = {
        "vqvae": {"vocab_size": args.vocab, "z_channels": args.z, "ch": args.ch, "ch_mult": list(args.ch_mult),
                  "num_res_blocks": args.res_blocks, "share_quant_resi": args.share_quant_resi,
                  "quant_resi": 0.5, "patch_nums": list(args.patch_nums),
                  "codebook_scale": "N(0,1) times 0.5; GroupNorm affine U(0.5,1.5)/U(-0.2,0.2)"},
        "var": {"depth": args.depth, "embed_dim": args.width, "num_heads": args.heads, "num_classes": args.classes,
                "attn_l2_norm": True, "shared_aln": False, "norm_eps": 1e-6, "mlp_ratio": 4.0,
                "init": "PyTorch defaults; scale_mul U(0.5,3); q/v bias N(0,0.1)"},
        "tokens_total": sum(p * p for p in args.patch_nums),
        "seeds": {"vqvae_and_image": args.seed_vae, "var": args.seed_var},
        "generation": {"class_label": c, "cfg": args.cfg, "top_k": 1, "top_p": 0.0, "more_smooth": False,
                       "note": "greedy: output image in [0,1] (VAR returns (img+1)/2)"},
        "made_by": "tools/var_fixtures/make_fixture.py " + " ".join(sys.argv[1:]),
        "torch": torch.__version__,
    }
    with open(os.path.join(args.out, "meta.json"), "w") as fh:
        json.dump(meta, fh, indent=1)


if __name__ == "__main__":
    main()
