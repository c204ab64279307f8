//! `var bench`: the tokenizer's encoding throughput on synthetic images, per thread count.

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use var::bench::{bench_encode, synthetic_images};

use super::load_vae;

/// Arguments of `var bench`.
#[derive(clap::Args)]
pub struct BenchArgs {
    /// Scale schedule of the tokenizer (not stored in checkpoints).
    #[arg(long, default_value = "1,2,3,4,5,6,8,10,13,16", value_delimiter = ',')]
    patch_nums: Vec<usize>,
    /// VQ-VAE checkpoint.
    #[arg(long)]
    vqvae: PathBuf,
    /// Images to encode per measurement (synthetic, at the tokenizer's size).
    #[arg(long, default_value_t = 16, value_parser = crate::cmd::flags::count)]
    images: usize,
    /// Images per batch.
    #[arg(long, default_value_t = 8, value_parser = crate::cmd::flags::count)]
    batch: usize,
    /// Thread counts to measure (default: 1 and all cores).
    #[arg(long, value_delimiter = ',', value_parser = crate::cmd::flags::threads)]
    threads: Vec<usize>,
    /// Print JSON lines instead of text.
    #[arg(long)]
    json: bool,
}

pub(super) fn bench(a: BenchArgs, dev: &Device) -> Result<i32> {
    let vae = load_vae(&a.vqvae, &a.patch_nums, dev)?;
    let imgs = synthetic_images(a.images, vae.image_size() as u32);
    let all = std::thread::available_parallelism()
        .map(|n| n.get())
        .unwrap_or(1);
    let threads = if a.threads.is_empty() {
        vec![1, all]
    } else {
        a.threads.clone()
    };
    for t in threads {
        let f = bench_encode(&vae, &imgs, a.batch, t)?;
        if a.json {
            println!("{}", serde_json::to_string(&f)?);
        } else {
            println!(
                "encode {}: {} images {}x{}, batch {}, {} thread(s): {:.2} images/s ({:.2} s)",
                a.vqvae.display(),
                f.images,
                vae.image_size(),
                vae.image_size(),
                f.batch,
                f.threads,
                f.images_per_s,
                f.seconds
            );
        }
    }
    Ok(0)
}
