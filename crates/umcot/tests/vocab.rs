//! The FantasyVLN vocabulary on the tiny tokenizer: ids, order, lookups, idempotence.

use qwen25vl::tokenizer::QwenTokenizer;
use umcot::vocab::{extend_tokenizer, FantasyTokens, FANTASY_NAMED_TOKENS, VAR_TOKEN_COUNT};

#[test]
fn fantasy_tokens_ids_and_order() {
    let mut tok = QwenTokenizer::tiny().unwrap();
    let (ext, t) = extend_tokenizer(&mut tok).unwrap();
    assert_eq!(ext.first_new_id, 600);
    assert_eq!(ext.tokenizer_len, 600 + 15 + VAR_TOKEN_COUNT);
    assert_eq!(t.action_ids(), [600, 601, 602, 603]);
    assert_eq!(
        (t.nav, t.think_start, t.think_end, t.var_start, t.var_end),
        (604, 605, 606, 607, 608)
    );
    assert_eq!((t.answer_start, t.answer_end), (609, 610));
    assert_eq!(
        (
            t.textual_think,
            t.visual_think,
            t.no_textual_think,
            t.no_visual_think
        ),
        (611, 612, 613, 614)
    );
    assert_eq!(t.var_base, 615);
    assert_eq!(t.var_id(4096).unwrap(), 4711);
    assert!(t.var_id(4097).is_err());
    assert_eq!(t.var_code(615 + 42), Some(42));
    assert_eq!(t.name_of(612).as_deref(), Some("<visual_think>"));
    assert_eq!(t.name_of(615 + 7).as_deref(), Some("<|7|>"));
    assert_eq!(t.gating(false, true), [613, 612]);
    for (k, name) in FANTASY_NAMED_TOKENS.iter().enumerate() {
        assert_eq!(tok.token_to_id(name), Some(600 + k as u32));
    }
    assert_eq!(FantasyTokens::from_tokenizer(&tok).unwrap(), t);
    // Idempotent.
    let mut tok2 = tok.clone();
    assert_eq!(extend_tokenizer(&mut tok2).unwrap(), (ext, t));
    assert_eq!(tok2.vocab_size(), tok.vocab_size());
    // The extended tokenizer survives a save / load.
    let dir = tempfile::tempdir().unwrap();
    tok.save(dir.path().join("tokenizer.json")).unwrap();
    let back = QwenTokenizer::from_model_dir(dir.path()).unwrap();
    assert_eq!(FantasyTokens::from_tokenizer(&back).unwrap(), t);
    // Not extended: a clear error.
    let err = FantasyTokens::from_tokenizer(&QwenTokenizer::tiny().unwrap())
        .unwrap_err()
        .to_string();
    assert!(err.contains("<|0|>") && err.contains("extension"), "{err}");
}
