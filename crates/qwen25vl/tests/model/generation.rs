//! Generation modes: constrained greedy decoding, reproducible seeded sampling and `select_token`.

use candle_core::{Device, Tensor};
use qwen25vl::generate::{select_token, GenerateOptions, Generator, Prompt, Sampling};
use rand::SeedableRng;

use crate::support::loaded_prompt;

#[test]
fn constrained_and_sampled_generation() {
    let (fx, m, emb, ids) = loaded_prompt();
    let p = Prompt {
        ids: &ids,
        image_embeds: Some(&emb),
        grids: &fx.grids,
    };
    let allowed = vec![10u32, 20, 30, 40];
    let opts = GenerateOptions {
        max_new_tokens: 5,
        sampling: Sampling::Greedy,
        allowed_tokens: Some(allowed.clone()),
        stop_tokens: vec![],
        ..Default::default()
    };
    let out = Generator::new(&m).generate(&p, &opts).unwrap();
    assert_eq!(out.len(), 5);
    assert!(out.iter().all(|t| allowed.contains(t)), "{out:?}");
    // Seeded sampling is reproducible, for more than one seed.
    for seed in [3, 4] {
        let sample = || {
            let sampling = Sampling::Sample {
                temperature: 1.5,
                top_p: 0.9,
                seed,
            };
            let opts = GenerateOptions {
                sampling,
                max_new_tokens: 6,
                ..Default::default()
            };
            Generator::new(&m).generate(&p, &opts).unwrap()
        };
        assert_eq!(
            sample(),
            sample(),
            "seed {seed}: seeded sampling must be reproducible"
        );
    }
    // top_p tiny => greedy.
    let logits = Tensor::new(&[0.1f32, 2.0, 1.9, -1.0], &Device::Cpu).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    for _ in 0..20 {
        let t = select_token(
            &logits,
            Sampling::Sample {
                temperature: 1.0,
                top_p: 1e-6,
                seed: 0,
            },
            None,
            &mut rng,
        )
        .unwrap();
        assert_eq!(t, 1);
    }
    let t = select_token(&logits, Sampling::Greedy, Some(&[0, 3]), &mut rng).unwrap();
    assert_eq!(t, 0);
    assert!(select_token(&logits, Sampling::Greedy, Some(&[9]), &mut rng).is_err());
}
