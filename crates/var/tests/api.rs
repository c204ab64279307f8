//! The image API used by the data pipeline, loading (pth, safetensors, the shipped domain
//! tokenizer), bad-input errors that name the key or value, and a tiny training run.

use candle_core::{DType, Device, Tensor};
use image::RgbImage;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use var::bench::synthetic_images;
use var::train::{recon_table, save, train, TrainOptions};
use var::{Preprocess, Var, VqVae, VqVaeConfig};

fn tiny_b() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/tiny_b")
}

fn tiny_opts() -> var::LoadOptions {
    let patch_nums = var::check::fixture_patch_nums(&tiny_b()).unwrap();
    assert_eq!(patch_nums, vec![1, 2, 3, 4, 6, 8, 11, 16]);
    var::LoadOptions {
        patch_nums,
        ..Default::default()
    }
}

fn load_tiny() -> VqVae {
    VqVae::load_with(&tiny_b().join("vqvae.pth"), &Device::Cpu, &tiny_opts()).expect("tiny_b loads")
}

fn err_text<T: std::fmt::Debug>(r: anyhow::Result<T>) -> String {
    format!("{:#}", r.expect_err("an error"))
}

/// The state dict of tiny_b, written back as safetensors after `edit`.
fn edited_checkpoint(dir: &Path, edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> PathBuf {
    let mut map: HashMap<String, Tensor> =
        candle_core::pickle::read_all(tiny_b().join("vqvae.pth"))
            .unwrap()
            .into_iter()
            .collect();
    edit(&mut map);
    let p = dir.join("edited.safetensors");
    candle_core::safetensors::save(&map, &p).unwrap();
    p
}

#[test]
fn pth_and_safetensors_give_the_same_tokens_and_batching_does_not_change_them() {
    let vae = load_tiny();
    let tmp = tempfile::tempdir().unwrap();
    let st = edited_checkpoint(tmp.path(), |_| {});
    let vae2 = VqVae::load_with(&st, &Device::Cpu, &tiny_opts()).unwrap();
    let s = vae.image_size() as u32;
    let imgs = synthetic_images(9, s);
    let sn = vae.cfg.patch_nums.len();
    let all = vae
        .encode_images_with(&imgs, sn, Preprocess::Strict)
        .unwrap();
    assert_eq!(all.len(), 9);
    for (i, per_scale) in all.iter().enumerate() {
        assert_eq!(per_scale.len(), sn);
        for (si, t) in per_scale.iter().enumerate() {
            assert_eq!(t.len(), vae.cfg.patch_nums[si].pow(2));
            assert!(t.iter().all(|&id| (id as usize) < vae.cfg.vocab_size));
        }
        let one = vae2
            .encode_images_with(&imgs[i..i + 1], sn, Preprocess::Strict)
            .unwrap();
        assert_eq!(
            &one[0], per_scale,
            "image {i}: batched vs single / pth vs safetensors"
        );
    }
    // Decoding the true tokens of every scale equals the reconstruction from f_hat.
    let dec = vae.decode_tokens(&all[..2], sn).unwrap();
    assert_eq!(dec.len(), 2);
    assert_eq!(dec[0].dimensions(), (s, s));
    let x = var::image_io::images_to_tensor(&imgs[..2], &Device::Cpu).unwrap();
    let rec = vae.reconstruct_prefixes(&x, &[sn]).unwrap().remove(0);
    let rec_imgs = var::image_io::tensor_to_images(&rec).unwrap();
    assert_eq!(dec, rec_imgs);
}

#[test]
fn encode_images_uses_the_var_eval_transform_on_other_sizes() {
    let vae = load_tiny();
    let s = vae.image_size() as u32;
    let big = synthetic_images(1, s * 2 + 10).remove(0);
    let toks = vae.encode_images(std::slice::from_ref(&big)).unwrap();
    assert_eq!(toks[0].len(), vae.cfg.patch_nums.len());
}

#[test]
fn missing_key_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let p = edited_checkpoint(tmp.path(), |m| {
        m.remove("decoder.conv_out.bias");
    });
    let e = err_text(VqVae::load_with(&p, &Device::Cpu, &tiny_opts()));
    assert!(e.contains("decoder.conv_out.bias"), "{e}");
    let p = edited_checkpoint(tmp.path(), |m| {
        m.remove("quantize.embedding.weight");
    });
    let e = err_text(VqVae::load_with(&p, &Device::Cpu, &tiny_opts()));
    assert!(e.contains("missing key `quantize.embedding.weight`"), "{e}");
}

#[test]
fn wrong_shape_is_named() {
    let tmp = tempfile::tempdir().unwrap();
    let p = edited_checkpoint(tmp.path(), |m| {
        let w = m.get("encoder.mid.block_1.conv1.weight").unwrap();
        let (o, i, _, _) = w.dims4().unwrap();
        m.insert(
            "encoder.mid.block_1.conv1.weight".into(),
            Tensor::zeros((o, i, 1, 1), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = err_text(VqVae::load_with(&p, &Device::Cpu, &tiny_opts()));
    assert!(e.contains("encoder.mid.block_1.conv1.weight"), "{e}");
    let p = edited_checkpoint(tmp.path(), |m| {
        m.insert(
            "quantize.embedding.weight".into(),
            Tensor::zeros(7, DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = err_text(VqVae::load_with(&p, &Device::Cpu, &tiny_opts()));
    assert!(
        e.contains("quantize.embedding.weight") && e.contains("[7]"),
        "{e}"
    );
    // A VAR checkpoint whose positions do not fit the schedule.
    let var = tiny_b().join("var.pth");
    let e = err_text(Var::load(&var, &Device::Cpu, &[1, 2, 3], None));
    assert!(e.contains("pos_1LC"), "{e}");
}

#[test]
fn wrong_image_size_is_named() {
    let vae = load_tiny();
    let img = RgbImage::new(40, 30);
    let e = err_text(vae.encode_images_with(&[img], 2, Preprocess::Strict));
    assert!(e.contains("40x30"), "{e}");
    let x = Tensor::zeros((1, 3, 8, 8), DType::F32, &Device::Cpu).unwrap();
    let e = err_text(vae.encode_f(&x));
    assert!(e.contains("[1, 3, 8, 8]"), "{e}");
}

#[test]
fn token_outside_the_vocabulary_is_named() {
    let vae = load_tiny();
    let v = vae.cfg.vocab_size as u32;
    let good = vec![vec![0u32], vec![1, 2, 3, 4]];
    assert_eq!(
        vae.decode_tokens(std::slice::from_ref(&good), 2)
            .unwrap()
            .len(),
        1
    );
    let bad = vec![vec![0u32], vec![1, 2, v, 4]];
    let e = err_text(vae.decode_tokens(&[bad], 2));
    assert!(
        e.contains(&format!("id {v}")) && e.contains("scale 2"),
        "{e}"
    );
    let short = vec![vec![0u32], vec![1, 2, 3]];
    let e = err_text(vae.decode_tokens(&[short], 2));
    assert!(e.contains("3 tokens, expected 4"), "{e}");
}

#[test]
fn the_shipped_domain_tokenizer_loads_and_encodes_simulator_sized_views() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/var_domain/vqvae.safetensors");
    let vae = VqVae::load(&p, &Device::Cpu).expect("shipped tokenizer loads");
    assert_eq!(vae.cfg.patch_nums, var::DEFAULT_PATCH_NUMS.to_vec());
    assert!(vae.cfg.vocab_size <= 4096);
    let views = synthetic_images(2, 366);
    let toks = vae
        .encode_images_with(&views, 4, Preprocess::Exact)
        .unwrap();
    assert_eq!(toks.len(), 2);
    let lens: Vec<usize> = toks[0].iter().map(|t| t.len()).collect();
    assert_eq!(lens, vec![1, 4, 9, 16]);
    assert!(toks
        .iter()
        .flatten()
        .flatten()
        .all(|&id| (id as usize) < vae.cfg.vocab_size));
    // The same checkpoint read from memory (as a binary that embeds it) gives the same tokens;
    // bytes that are not safetensors are an error naming what stood for the file.
    let bytes = std::fs::read(&p).unwrap();
    let name = Path::new("built-in vqvae.safetensors");
    let opts = var::LoadOptions::default();
    let mem = VqVae::load_safetensors_bytes(&bytes, name, &Device::Cpu, &opts).unwrap();
    assert_eq!(
        mem.encode_images_with(&views, 4, Preprocess::Exact)
            .unwrap(),
        toks
    );
    let e = err_text(VqVae::load_safetensors_bytes(
        b"not safetensors",
        name,
        &Device::Cpu,
        &opts,
    ));
    assert!(e.contains("built-in vqvae.safetensors"), "{e}");
}

#[test]
fn tiny_training_lowers_the_loss_and_round_trips_through_safetensors() {
    let cfg = VqVaeConfig {
        vocab_size: 16,
        z_channels: 4,
        ch: 32,
        ch_mult: vec![1, 1],
        num_res_blocks: 1,
        using_sa: false,
        using_mid_sa: false,
        share_quant_resi: 2,
        patch_nums: vec![1, 2, 4],
        ..VqVaeConfig::default()
    };
    assert_eq!(cfg.image_size(), 8);
    let imgs = synthetic_images(4, 8);
    let opts = TrainOptions {
        cfg: cfg.clone(),
        steps: 30,
        batch: 4,
        lr: 3e-3,
        weight_decay: 0.0,
        seed: 1,
        restart_every: 10,
        half: false,
        init: None,
    };
    let mut recs = Vec::new();
    let vm = train(&imgs, &opts, |s| {
        assert!(s.rec.is_finite() && s.vq.is_finite());
        recs.push(s.rec);
        true
    })
    .unwrap();
    assert_eq!(recs.len(), 30);
    let first = recs[..3].iter().sum::<f32>() / 3.0;
    let last = recs[27..].iter().sum::<f32>() / 3.0;
    assert!(
        last < first,
        "reconstruction loss did not fall: {first} -> {last}"
    );
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("tok.safetensors");
    save(&vm, &cfg, false, &p).unwrap();
    let vae = VqVae::load_with(
        &p,
        &Device::Cpu,
        &var::LoadOptions {
            patch_nums: cfg.patch_nums.clone(),
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(vae.cfg.vocab_size, 16);
    assert_eq!(vae.cfg.ch_mult, vec![1, 1]);
    assert!(!vae.cfg.using_sa);
    let rows = recon_table(&vae, &imgs, &[1, 3]).unwrap();
    assert!(rows.iter().all(|r| r.mse.is_finite()));
    assert_eq!(rows[1].tokens, 21);
    // Early stop: the callback returning false ends training after that step.
    let mut n = 0;
    train(
        &imgs,
        &TrainOptions {
            steps: 10,
            ..opts.clone()
        },
        |_| {
            n += 1;
            n < 2
        },
    )
    .unwrap();
    assert_eq!(n, 2);
    // An absurd learning rate diverges: the run stops with an error naming the step.
    let Err(e) = train(
        &imgs,
        &TrainOptions {
            steps: 10,
            lr: 1e30,
            ..opts.clone()
        },
        |_| true,
    ) else {
        panic!("a run with lr 1e30 trained to the end");
    };
    let e = format!("{e:#}");
    assert!(
        e.contains("diverged at step") && e.contains("lower --lr"),
        "{e}"
    );
    // Continuing from the saved weights starts at the trained loss, not at the random one.
    let mut cont = Vec::new();
    train(
        &imgs,
        &TrainOptions {
            steps: 1,
            init: Some(p.clone()),
            ..opts.clone()
        },
        |s| {
            cont.push(s.rec);
            true
        },
    )
    .unwrap();
    assert!(
        cont[0] < first,
        "continued run starts at {} (random init {first})",
        cont[0]
    );
}
