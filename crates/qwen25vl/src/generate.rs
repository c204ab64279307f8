//! Generation with a KV cache: greedy, seeded temperature/top-p sampling, and decoding
//! constrained to an allowed token set (e.g. the action tokens). A prompt whose prefix is already
//! in the cache (same tokens, same image embeddings) reuses it and runs only the new suffix.

use crate::model::Qwen25VL;
use crate::text::KvCache;
use crate::vision::Grid;
use anyhow::{bail, Context, Result};
use candle_core::{DType, Tensor};
use rand::{Rng, SeedableRng};

/// How the next token is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    /// Arg-max.
    Greedy,
    /// Temperature + nucleus sampling with a seeded generator.
    Sample {
        /// Softmax temperature (> 0).
        temperature: f64,
        /// Nucleus mass in (0, 1].
        top_p: f64,
        /// RNG seed.
        seed: u64,
    },
}

/// Options of [`Generator::generate`].
#[derive(Debug, Clone)]
pub struct GenerateOptions {
    /// Maximum new tokens.
    pub max_new_tokens: usize,
    /// Token choice.
    pub sampling: Sampling,
    /// If set, only these ids may be generated.
    pub allowed_tokens: Option<Vec<u32>>,
    /// Generation stops after emitting one of these (it is included in the output).
    pub stop_tokens: Vec<u32>,
    /// `(token, bias)` added to the token's logit before every choice (a decoding-time prior,
    /// e.g. towards the policy's `stop`); empty: the logits as the model gives them.
    pub logit_bias: Vec<(u32, f32)>,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self {
            max_new_tokens: 16,
            sampling: Sampling::Greedy,
            allowed_tokens: None,
            stop_tokens: Vec::new(),
            logit_bias: Vec::new(),
        }
    }
}

/// A prompt: token ids with image tokens already expanded, the images' merged embeddings
/// (concatenated in order) and their grids.
#[derive(Debug, Clone, Copy)]
pub struct Prompt<'a> {
    /// Token ids.
    pub ids: &'a [u32],
    /// `[N, hidden]` embeddings for the `N` image tokens; `None` when there are none.
    pub image_embeds: Option<&'a Tensor>,
    /// `image_grid_thw` rows.
    pub grids: &'a [Grid],
}

fn mix(h: u64, x: u64) -> u64 {
    let mut z = h ^ x
        .wrapping_add(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(h << 6)
        .wrapping_add(h >> 2);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

fn token_key(t: u32) -> u64 {
    mix(0x7465_7874, t as u64)
}

/// Picks the next token from `logits` `[vocab]`.
pub fn select_token(
    logits: &Tensor,
    sampling: Sampling,
    allowed: Option<&[u32]>,
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<u32> {
    select_token_biased(logits, sampling, allowed, &[], rng)
}

/// [`select_token`] with `(token, bias)` pairs added to the logits first.
pub fn select_token_biased(
    logits: &Tensor,
    sampling: Sampling,
    allowed: Option<&[u32]>,
    bias: &[(u32, f32)],
    rng: &mut rand_chacha::ChaCha8Rng,
) -> Result<u32> {
    let mut v: Vec<f32> = logits.to_dtype(DType::F32)?.flatten_all()?.to_vec1()?;
    for &(t, b) in bias {
        match v.get_mut(t as usize) {
            Some(x) => *x += b,
            None => bail!(
                "logit bias for token {t} outside the vocabulary of {}",
                v.len()
            ),
        }
    }
    if let Some(a) = allowed {
        if a.is_empty() {
            bail!("the allowed token set is empty");
        }
        let mut masked = vec![f32::NEG_INFINITY; v.len()];
        for &t in a {
            let t = t as usize;
            if t >= v.len() {
                bail!("allowed token {t} is outside the vocabulary of {}", v.len());
            }
            masked[t] = v[t];
        }
        v = masked;
    }
    // A NaN or +inf logit (a diverged model) has no arg-max and no distribution: say so
    // rather than return token 0 or panic while sorting.
    if let Some(i) = v.iter().position(|x| x.is_nan() || *x == f32::INFINITY) {
        bail!(
            "logit of token {i} is {}: the model's output is not finite (diverged weights?)",
            v[i]
        );
    }
    if !v.iter().any(|x| x.is_finite()) {
        bail!("every candidate logit is -inf: no token can be chosen");
    }
    match sampling {
        Sampling::Greedy => {
            // First maximum, like torch.argmax.
            let mut best = 0usize;
            for (i, &x) in v.iter().enumerate() {
                if x > v[best] {
                    best = i;
                }
            }
            Ok(best as u32)
        }
        Sampling::Sample {
            temperature, top_p, ..
        } => {
            if temperature <= 0.0 || !(top_p > 0.0 && top_p <= 1.0) {
                bail!("sampling needs temperature > 0 and top_p in (0, 1], got {temperature}, {top_p}");
            }
            let m = v.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
            let mut probs: Vec<(usize, f64)> = v
                .iter()
                .enumerate()
                .map(|(i, &x)| (i, (((x - m) as f64) / temperature).exp()))
                .filter(|p| p.1 > 0.0)
                .collect();
            let total: f64 = probs.iter().map(|p| p.1).sum();
            probs.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            let mut keep = 0;
            let mut cum = 0.0;
            for p in &probs {
                cum += p.1 / total;
                keep += 1;
                if cum >= top_p {
                    break;
                }
            }
            probs.truncate(keep.max(1));
            let mass: f64 = probs.iter().map(|p| p.1).sum();
            let mut r = rng.random::<f64>() * mass;
            for p in &probs {
                r -= p.1;
                if r <= 0.0 {
                    return Ok(p.0 as u32);
                }
            }
            probs
                .last()
                .map(|p| p.0 as u32)
                .context("no token has a positive probability")
        }
    }
}

/// A decoding session over one model with its own KV cache.
pub struct Generator<'m> {
    model: &'m Qwen25VL,
    cache: KvCache,
}

impl<'m> Generator<'m> {
    /// A session with an empty cache.
    pub fn new(model: &'m Qwen25VL) -> Self {
        Self {
            model,
            cache: KvCache::new(),
        }
    }

    /// The KV cache (e.g. to see how many positions are cached).
    pub fn cache(&self) -> &KvCache {
        &self.cache
    }

    /// Drops the cache.
    pub fn reset(&mut self) {
        self.cache.clear();
    }

    fn fingerprints(&self, p: &Prompt) -> Result<Vec<u64>> {
        let img_tok = self.model.config().image_token_id;
        let rows: Option<Vec<Vec<f32>>> = match p.image_embeds {
            Some(e) => Some(e.to_dtype(DType::F32)?.to_vec2()?),
            None => None,
        };
        let mut k = 0;
        let mut out = Vec::with_capacity(p.ids.len());
        for &t in p.ids {
            if t == img_tok {
                let row = rows.as_ref().and_then(|r| r.get(k));
                let Some(row) = row else {
                    bail!("prompt has more image tokens than image embedding rows")
                };
                let mut h = mix(0x696d_6167, k as u64);
                for x in row {
                    h = mix(h, x.to_bits() as u64);
                }
                out.push(h);
                k += 1;
            } else {
                out.push(token_key(t));
            }
        }
        Ok(out)
    }

    /// Runs the prompt, reusing any cached prefix; returns the last position's logits `[vocab]`
    /// and how many positions were reused from the cache.
    pub fn prefill(&mut self, p: &Prompt) -> Result<(Tensor, usize)> {
        if p.ids.is_empty() {
            bail!("empty prompt");
        }
        let ri = self.model.rope_index(p.ids, None, p.grids)?;
        let keys = self.fingerprints(p)?;
        let common = self
            .cache
            .keys
            .iter()
            .zip(&keys)
            .take_while(|(a, b)| a == b)
            .count()
            .min(keys.len() - 1);
        self.cache.truncate(common);
        let img_tok = self.model.config().image_token_id;
        let img_before = p.ids[..common].iter().filter(|&&t| t == img_tok).count();
        let img_after = p.ids[common..].iter().filter(|&&t| t == img_tok).count();
        let suffix = &p.ids[common..];
        let dev = self.model.device();
        let ids_t = Tensor::from_vec(suffix.to_vec(), (1, suffix.len()), dev)?;
        let img = match p.image_embeds {
            Some(e) if img_after > 0 => Some(e.narrow(0, img_before, img_after)?),
            _ => None,
        };
        let embeds = self.model.splice(&ids_t, img.as_ref())?;
        let pos = [
            &ri.pos[0][common..],
            &ri.pos[1][common..],
            &ri.pos[2][common..],
        ];
        let logits = self.model.forward_cached(&embeds, pos, &mut self.cache)?;
        self.cache.keys = keys;
        self.cache.rope_delta = ri.rope_delta;
        Ok((logits, common))
    }

    /// Feeds one token after the cached sequence; returns its logits `[vocab]`.
    pub fn step(&mut self, token: u32) -> Result<Tensor> {
        if self.cache.is_empty() {
            bail!("step() needs a prefilled cache");
        }
        let p = self.cache.len() as i64 + self.cache.rope_delta;
        let ids_t = Tensor::from_vec(vec![token], (1, 1), self.model.device())?;
        let embeds = self.model.model.embed(&ids_t)?;
        let pos = [p];
        let logits = self
            .model
            .forward_cached(&embeds, [&pos, &pos, &pos], &mut self.cache)?;
        self.cache.keys.push(token_key(token));
        Ok(logits)
    }

    /// Prefills `prompt` and generates up to `opts.max_new_tokens` tokens.
    pub fn generate(&mut self, prompt: &Prompt, opts: &GenerateOptions) -> Result<Vec<u32>> {
        let seed = match opts.sampling {
            Sampling::Sample { seed, .. } => seed,
            Sampling::Greedy => 0,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let (mut logits, _) = self.prefill(prompt)?;
        let mut out = Vec::with_capacity(opts.max_new_tokens);
        for i in 0..opts.max_new_tokens {
            let t = select_token_biased(
                &logits,
                opts.sampling,
                opts.allowed_tokens.as_deref(),
                &opts.logit_bias,
                &mut rng,
            )?;
            out.push(t);
            if opts.stop_tokens.contains(&t) || i + 1 == opts.max_new_tokens {
                break;
            }
            logits = self.step(t)?;
        }
        Ok(out)
    }
}
