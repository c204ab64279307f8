//! The batch split of `VqVae::encode_tensor` over rayon's threads (one sub-batch per thread)
//! gives every image the ids it gets alone on one thread.

use candle_core::Device;
use std::path::Path;
use var::bench::synthetic_images;
use var::image_io::images_to_tensor;
use var::VqVae;

fn ids_on(threads: usize, vae: &VqVae, x: &candle_core::Tensor) -> Vec<Vec<u32>> {
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| vae.encode_tensor(x, vae.cfg.patch_nums.len()))
        .unwrap()
        .iter()
        .map(|t| t.flatten_all().unwrap().to_vec1::<u32>().unwrap())
        .collect()
}

#[test]
fn sub_batches_on_threads_give_the_ids_of_one_thread() {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/var_domain/vqvae.safetensors");
    let vae = VqVae::load(&p, &Device::Cpu).unwrap();
    // 5 images: uneven sub-batches (2 + 3 on two threads, 1 + 2 + 2 on three).
    let images = synthetic_images(5, vae.image_size() as u32);
    let x = images_to_tensor(&images, &Device::Cpu).unwrap();
    let one = ids_on(1, &vae, &x);
    assert_eq!(one.len(), vae.cfg.patch_nums.len());
    assert_eq!(ids_on(2, &vae, &x), one);
    assert_eq!(ids_on(3, &vae, &x), one);
    // Each image alone gets its part of the batch's ids.
    for (i, img) in images.iter().enumerate() {
        let xi = images_to_tensor(std::slice::from_ref(img), &Device::Cpu).unwrap();
        let alone = ids_on(2, &vae, &xi);
        for (si, ids) in alone.iter().enumerate() {
            let l = ids.len();
            assert_eq!(
                ids[..],
                one[si][i * l..(i + 1) * l],
                "image {i}, scale {si}"
            );
        }
    }
}
