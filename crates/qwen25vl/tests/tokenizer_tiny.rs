//! The tiny BPE tokenizer asset: special ids, agreement with the tiny fixture, round trips.
//! (Its reproducibility from the instruction corpus is umcot's test: the corpus is the
//! method's, `umcot/tests/tiny_tokenizer.rs`.)

use qwen25vl::tokenizer::{QwenTokenizer, TINY_SPECIAL_ORDER, TINY_VOCAB_SIZE};

mod common;

#[test]
fn tiny_tokenizer_special_ids_match_the_fixture_config() {
    let tok = QwenTokenizer::tiny().unwrap();
    assert_eq!(tok.vocab_size(), TINY_VOCAB_SIZE);
    let base = TINY_VOCAB_SIZE - TINY_SPECIAL_ORDER.len();
    for (k, t) in TINY_SPECIAL_ORDER.iter().enumerate() {
        assert_eq!(tok.token_to_id(t), Some((base + k) as u32), "{t}");
    }
    let cfg_path = common::upstream_tiny().join("config.json");
    let cfg: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(cfg_path).unwrap()).unwrap();
    let id = |k: &str| cfg[k].as_u64().unwrap() as u32;
    tok.check_vision_ids(
        id("image_token_id"),
        id("video_token_id"),
        id("vision_start_token_id"),
        id("vision_end_token_id"),
    )
    .unwrap();
    assert_eq!(
        cfg["vocab_size"].as_u64().unwrap() as usize,
        tok.vocab_size()
    );
    // A wrong config id is a clear error.
    let err = tok
        .check_vision_ids(1, 597, 598, 599)
        .unwrap_err()
        .to_string();
    assert!(err.contains("image_token_id"), "{err}");
}

#[test]
fn tiny_tokenizer_round_trips_text() {
    let tok = QwenTokenizer::tiny().unwrap();
    for text in [
        "Find the towel in the bathroom, then bring it to the bed in the bedroom.",
        "Go to the sink in the kitchen and finally the couch in the living room.",
        "naïve Ünïcödé – 你好 😀 1234",
    ] {
        let ids = tok.encode(text).unwrap();
        assert!(ids.iter().all(|&i| (i as usize) < TINY_VOCAB_SIZE));
        assert_eq!(tok.decode(&ids, false).unwrap(), text);
    }
    // Common corpus words compress (the BPE learned merges).
    let ids = tok.encode("Find the towel in the bathroom").unwrap();
    assert!(ids.len() < 15, "{} tokens", ids.len());
    // Special tokens inside text are single ids.
    let s = tok.specials();
    assert_eq!(tok.encode("<|im_start|>user\n").unwrap()[0], s.im_start);
    assert_eq!(
        tok.encode("<|vision_start|><|image_pad|><|vision_end|>")
            .unwrap(),
        vec![s.vision_start, s.image_pad, s.vision_end]
    );
}

#[test]
fn bad_tokenizer_files_are_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let missing = dir.path().join("nope/tokenizer.json");
    let err = format!("{:#}", QwenTokenizer::from_file(&missing).unwrap_err());
    assert!(err.contains("nope/tokenizer.json"), "{err}");

    let bad = dir.path().join("tokenizer.json");
    std::fs::write(&bad, "{ not json").unwrap();
    let err = format!("{:#}", QwenTokenizer::from_file(&bad).unwrap_err());
    assert!(err.contains(&bad.display().to_string()), "{err}");

    // A valid tokenizer without Qwen's specials names the missing token.
    let corpus: Vec<String> = (0..200)
        .map(|i| format!("word{} another sentence {}", i % 17, i % 5))
        .collect();
    let mut plain = tokenizers::Tokenizer::new(tokenizers::models::bpe::BPE::default());
    plain.with_pre_tokenizer(Some(
        tokenizers::pre_tokenizers::byte_level::ByteLevel::default(),
    ));
    let mut trainer: tokenizers::models::TrainerWrapper =
        tokenizers::models::bpe::BpeTrainerBuilder::new()
            .vocab_size(300)
            .show_progress(false)
            .build()
            .into();
    plain.train(&mut trainer, corpus.iter()).unwrap();
    plain.save(&bad, false).unwrap();
    let err = format!("{:#}", QwenTokenizer::from_file(&bad).unwrap_err());
    assert!(err.contains("<|endoftext|>"), "{err}");
}
