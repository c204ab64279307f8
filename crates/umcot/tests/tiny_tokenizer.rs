//! The shipped 600-id tiny tokenizer (`assets/tokenizer_tiny`, embedded as
//! [`qwen25vl::tokenizer::TINY_TOKENIZER_JSON`]) is what the BPE trainer makes of the method's
//! instruction corpus.
//!
//! Regenerate the asset with
//! `cargo test -p umcot --test tiny_tokenizer -- --ignored regenerate_tiny_tokenizer`.

use qwen25vl::tokenizer::{self, QwenTokenizer, TINY_VOCAB_SIZE};
use umcot::tiny_tokenizer::instruction_corpus;

/// Instructions generated for the corpus.
const CORPUS_SIZE: usize = 4000;
/// Seed of the corpus generator.
const CORPUS_SEED: u64 = 20260113;

fn train() -> QwenTokenizer {
    let corpus =
        instruction_corpus(lhvln::rooms::ROOM_OBJECTS_JSON, CORPUS_SIZE, CORPUS_SEED).unwrap();
    tokenizer::train_tiny_bpe(&corpus, TINY_VOCAB_SIZE).unwrap()
}

#[test]
#[ignore = "writes assets/tokenizer_tiny/tokenizer.json"]
fn regenerate_tiny_tokenizer() {
    let tok = train();
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../assets/tokenizer_tiny/tokenizer.json");
    tok.save(path).unwrap();
}

#[test]
fn tiny_tokenizer_is_reproducible() {
    let retrained: serde_json::Value =
        serde_json::from_str(&train().to_json(false).unwrap()).unwrap();
    let shipped: serde_json::Value =
        serde_json::from_slice(tokenizer::TINY_TOKENIZER_JSON).unwrap();
    assert!(
        retrained == shipped,
        "retraining gives a different tokenizer than the shipped asset"
    );
}
