//! Property tests of the method crate's parsers: CoT answers (action parsing, think blocks),
//! `--var-scales`, TOML training configs and sample-store files. Every input gives `Ok` or a
//! clean `Err` (or, for the lenient action parser, a bounded list), never a panic.

use proptest::prelude::*;
use umcot::annotate::{validate_body, validate_think_block};
use umcot::prompt::parse_actions;
use umcot::train::TrainConfig;
use umcot::vcot::VarScales;

const TOML: &str = r#"[model]
preset = "tiny"
image_side = 56
lora_r = 8
[data]
samples = "s"
modes = ["non_cot", "t_cot"]
[train]
steps = 10
batch_size = 2
lr = 2e-3
warmup_ratio = 0.05
cot_every = 1
"#;

fn mutated(text: &str, at: usize, len: usize, patch: &str) -> String {
    let mut a = at % text.len();
    let mut b = (a + len).min(text.len());
    while !text.is_char_boundary(a) {
        a -= 1;
    }
    while !text.is_char_boundary(b) {
        b += 1;
    }
    format!("{}{patch}{}", &text[..a], &text[b..])
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn answers_parse_to_bounded_actions(text in "(<answer>|</answer>|<\\|forward\\|>|<\\|stop\\|>|<\\||\\|>|[a-z ]){0,30}", max in 1usize..6) {
        let a = parse_actions(&text, max);
        prop_assert!(a.len() <= max);
    }

    #[test]
    fn think_blocks_validate_or_err(text in "\\PC{0,80}") {
        let _ = validate_think_block(&text);
        let _ = validate_body(&text);
        let _ = VarScales::parse(&text);
        let _ = parse_actions(&text, 5);
    }

    #[test]
    fn toml_configs_parse_and_validate_or_err(at in 0usize..200, len in 0usize..10, patch in "[a-z0-9_=.\\[\\]\" \\n-]{0,10}") {
        let text = mutated(TOML, at, len, &patch);
        if let Ok(cfg) = toml::from_str::<TrainConfig>(&text) {
            let _ = cfg.validate();
        }
    }

    #[test]
    fn store_files_read_or_err(manifest in proptest::collection::vec(any::<u8>(), 0..200), samples in "\\PC{0,200}") {
        let dir = tempfile::tempdir().unwrap();
        std::fs::write(dir.path().join("manifest.json"), &manifest).unwrap();
        std::fs::write(dir.path().join("samples.jsonl"), &samples).unwrap();
        let _ = umcot::SampleStore::open(dir.path());
    }
}

#[test]
fn a_huge_scale_range_is_an_error_not_an_allocation() {
    let e = VarScales::parse("1-18446744073709551615")
        .unwrap_err()
        .to_string();
    assert!(e.contains("out of range"), "{e}");
}
