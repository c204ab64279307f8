//! Chat template, image-pad expansion, answer mask, vocabulary extension by given tokens and
//! the extended token matrices.

use candle_core::{DType, Device, Tensor, Var};
use qwen25vl::chat::{self, ChatOptions, Message, Part, Role, IGNORE_INDEX};
use qwen25vl::tokenizer::QwenTokenizer;
use qwen25vl::vocab::{self, TokenRows};

mod common;
use common::{added_id, added_tokens, CODE_TOKENS, NAMED_TOKENS};

fn extended() -> (QwenTokenizer, vocab::VocabExtension) {
    let mut tok = QwenTokenizer::tiny().unwrap();
    let ext = vocab::extend_tokenizer(&mut tok, &added_tokens()).unwrap();
    (tok, ext)
}

/// The ids the answer mask of `enc` selects, in order.
fn answer_ids(enc: &chat::Encoded) -> Vec<u32> {
    enc.input_ids
        .iter()
        .zip(&enc.answer_mask)
        .filter(|(_, &m)| m)
        .map(|(&i, _)| i)
        .collect()
}

/// The processor's expansion of rendered `text`: the k-th `<|image_pad|>` becomes `counts[k]`
/// copies.
fn expand_image_pads(text: &str, counts: &[usize]) -> String {
    let mut counts = counts.iter();
    let mut expanded = String::new();
    for (i, piece) in text.split("<|image_pad|>").enumerate() {
        if i > 0 {
            expanded.push_str(&"<|image_pad|>".repeat(*counts.next().unwrap()));
        }
        expanded.push_str(piece);
    }
    expanded
}

#[test]
fn render_matches_the_qwen25vl_template() {
    let msgs = vec![Message::new(
        Role::User,
        vec![
            Part::Image { merged_tokens: 16 },
            Part::text("Describe."),
            Part::Image { merged_tokens: 4 },
        ],
    )];
    let got = chat::render(
        &msgs,
        &ChatOptions {
            add_generation_prompt: true,
            ..Default::default()
        },
    );
    let want = "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n<|im_start|>user\n\
                <|vision_start|><|image_pad|><|vision_end|>Describe.<|vision_start|><|image_pad|><|vision_end|><|im_end|>\n\
                <|im_start|>assistant\n";
    assert_eq!(got, want);
    // An explicit system message replaces the default; add_vision_id numbers the images.
    let msgs = vec![
        Message::text(Role::System, "Be brief."),
        Message::new(
            Role::User,
            vec![Part::text("Look: "), Part::Image { merged_tokens: 1 }],
        ),
    ];
    let got = chat::render(
        &msgs,
        &ChatOptions {
            add_vision_id: true,
            ..Default::default()
        },
    );
    assert_eq!(
        got,
        "<|im_start|>system\nBe brief.<|im_end|>\n<|im_start|>user\nLook: Picture 1: <|vision_start|><|image_pad|><|vision_end|><|im_end|>\n"
    );
}

#[test]
fn encode_equals_tokenizing_the_expanded_render() {
    let (tok, _) = extended();
    let grid0 = [1, 8, 8];
    let grid1 = [1, 6, 10];
    let prompt = vec![Message::new(
        Role::User,
        vec![
            Part::text("Your historical pictures are: "),
            Part::image_from_grid(grid0, 2).unwrap(),
            Part::text(" and\n\nnow "),
            Part::image_from_grid(grid1, 2).unwrap(),
            Part::text(" Your mission is: find the bed in the bedroom."),
        ],
    )];
    let answer = "<no_textual_think><no_visual_think><think></think><var></var><answer><|forward|><|left|></answer>";
    for opts in [
        ChatOptions::default(),
        ChatOptions {
            add_vision_id: true,
            ..Default::default()
        },
    ] {
        let enc = chat::encode_sample(&tok, &prompt, answer, &opts).unwrap();
        let mut msgs = prompt.clone();
        msgs.push(Message::text(Role::Assistant, answer));
        let text = chat::render(&msgs, &opts);
        let expanded = expand_image_pads(&text, &[16, 15]);
        assert_eq!(enc.input_ids, tok.encode(&expanded).unwrap());
        let s = tok.specials();
        assert_eq!(
            enc.input_ids.iter().filter(|&&i| i == s.image_pad).count(),
            31
        );
        // The answer mask covers exactly the assistant content and its <|im_end|>.
        let masked = answer_ids(&enc);
        assert_eq!(
            tok.decode(&masked, false).unwrap(),
            format!("{answer}<|im_end|>")
        );
        let first = enc.answer_mask.iter().position(|&m| m).unwrap();
        let generation_prompt = chat::render(
            &prompt,
            &ChatOptions {
                add_generation_prompt: true,
                ..opts.clone()
            },
        );
        assert_eq!(
            tok.decode(&enc.input_ids[..first], false).unwrap(),
            expand_image_pads(&generation_prompt, &[16, 15])
        );
        let labels = enc.labels();
        assert_eq!(labels.len(), enc.len());
        assert!(labels[..first].iter().all(|&l| l == IGNORE_INDEX));
        assert_eq!(*enc.input_ids.last().unwrap(), tok.encode("\n").unwrap()[0]);
        assert_eq!(*labels.last().unwrap(), IGNORE_INDEX);
        // The generation prompt is the prefix up to the answer.
        let p = chat::encode_prompt(&tok, &prompt, &opts).unwrap();
        assert_eq!(p[..], enc.input_ids[..first]);
    }
}

#[test]
fn answer_mask_with_leading_newlines_in_the_answer() {
    let (tok, _) = extended();
    let prompt = vec![Message::text(Role::User, "go")];
    let answer = "\n\n<|stop|>";
    let enc = chat::encode_sample(&tok, &prompt, answer, &ChatOptions::default()).unwrap();
    let mut msgs = prompt.clone();
    msgs.push(Message::text(Role::Assistant, answer));
    assert_eq!(
        enc.input_ids,
        tok.encode(&chat::render(&msgs, &ChatOptions::default()))
            .unwrap()
    );
    let masked = answer_ids(&enc);
    assert!(tok
        .decode(&masked, false)
        .unwrap()
        .ends_with("<|stop|><|im_end|>"));
}

#[test]
fn bad_chat_input_is_an_error() {
    let (tok, _) = extended();
    assert!(chat::merged_tokens([1, 7, 8], 2).is_err());
    let msgs = vec![Message::new(
        Role::User,
        vec![Part::Image { merged_tokens: 0 }],
    )];
    assert!(chat::encode(&tok, &msgs, &ChatOptions::default()).is_err());
    let with_assistant = vec![Message::text(Role::Assistant, "x")];
    assert!(chat::encode_sample(&tok, &with_assistant, "y", &ChatOptions::default()).is_err());
}

#[test]
fn vocabulary_extension_ids_and_order() {
    let (tok, ext) = extended();
    assert_eq!(ext.first_new_id, 600);
    assert_eq!(ext.tokenizer_len, 600 + 15 + CODE_TOKENS);
    assert_eq!(ext.embedding_rows(600), 4712);
    assert_eq!(ext.embedding_rows(5000), 5000);
    for (k, name) in NAMED_TOKENS.iter().enumerate() {
        assert_eq!(tok.token_to_id(name), Some(added_id(k)));
        assert_eq!(tok.encode(name).unwrap(), vec![added_id(k)], "{name}");
    }
    assert_eq!(
        tok.encode("<|forward|><|4096|> <|0|>").unwrap()[..2],
        [601, 4711]
    );
    // Idempotent.
    let mut tok2 = tok.clone();
    assert_eq!(
        vocab::extend_tokenizer(&mut tok2, &added_tokens()).unwrap(),
        ext
    );
    assert_eq!(tok2.vocab_size(), tok.vocab_size());
    // The extended tokenizer survives a save / load.
    let dir = tempfile::tempdir().unwrap();
    tok.save(dir.path().join("tokenizer.json")).unwrap();
    let back = QwenTokenizer::from_model_dir(dir.path()).unwrap();
    let list = added_tokens();
    for (k, name) in list.iter().enumerate() {
        assert_eq!(back.token_to_id(name), Some(added_id(k)), "{name}");
    }
    // Tokens partly present (in another order) cannot form one range: a clear error.
    let mut partial = QwenTokenizer::tiny().unwrap();
    vocab::extend_tokenizer(&mut partial, &list[1..3]).unwrap();
    let err = vocab::extend_tokenizer(&mut partial, &list[..3])
        .unwrap_err()
        .to_string();
    assert!(err.contains("contiguous"), "{err}");
    assert!(vocab::extend_tokenizer(&mut partial, &[]).is_err());
}

#[test]
fn token_rows_extend_embed_project_and_gradients() {
    let dev = Device::Cpu;
    let (rows, hidden, first, new_rows) = (10usize, 6usize, 8usize, 13usize);
    let w = common::randn(1.0, (rows, hidden), 201).unwrap();
    let tr = TokenRows::extend(&w, first, new_rows).unwrap();
    assert_eq!(
        (tr.n_base(), tr.rows(), tr.hidden()),
        (first, new_rows, hidden)
    );
    let full = tr.weight().unwrap();
    assert_eq!(full.dims(), &[new_rows, hidden]);
    let mean: Vec<f32> = w
        .narrow(0, 0, first)
        .unwrap()
        .mean(0)
        .unwrap()
        .to_vec1()
        .unwrap();
    for r in first..new_rows {
        let row: Vec<f32> = full.get(r).unwrap().to_vec1().unwrap();
        for (a, b) in row.iter().zip(&mean) {
            assert!((a - b).abs() < 1e-6);
        }
    }
    // Base rows are untouched (including the old rows at first.. that get replaced).
    let d = (full.narrow(0, 0, first).unwrap() - w.narrow(0, 0, first).unwrap()).unwrap();
    assert_eq!(common::abs_max(&d), 0.0);
    // Make the new rows distinct, then compare the split lookup with a plain lookup.
    let extra = tr.extra.as_ref().unwrap();
    extra
        .set(&common::randn(1.0, (new_rows - first, hidden), 202).unwrap())
        .unwrap();
    let ids = Tensor::new(&[[0u32, 9, 7, 12], [8, 1, 11, 3]], &dev).unwrap();
    let e = tr.embed(&ids).unwrap();
    assert_eq!(e.dims(), &[2, 4, hidden]);
    let want = tr
        .weight()
        .unwrap()
        .embedding(&ids.flatten_all().unwrap())
        .unwrap()
        .reshape((2, 4, hidden))
        .unwrap();
    assert_eq!(common::abs_max(&(e.clone() - want).unwrap()), 0.0);
    assert!(tr.embed(&Tensor::new(&[13u32], &dev).unwrap()).is_err());
    // Gradient reaches exactly the rows of the new ids that were used.
    let loss = e.sqr().unwrap().sum_all().unwrap();
    let g = loss.backward().unwrap();
    let ge = g.get(extra.as_tensor()).expect("new rows get a gradient");
    let per_row: Vec<f32> = ge.abs().unwrap().sum(1).unwrap().to_vec1().unwrap();
    // Used new ids: 9, 12, 8, 11 -> rows 1, 4, 0, 3; row 2 (id 10) unused.
    assert!(per_row[0] > 0.0 && per_row[1] > 0.0 && per_row[3] > 0.0 && per_row[4] > 0.0);
    assert_eq!(per_row[2], 0.0);
    // Projection equals x W^T with the full matrix, and its gradient reaches the new rows.
    let x = common::randn(1.0, (3, hidden), 203).unwrap();
    let y = tr.project(&x).unwrap();
    let want = x.matmul(&tr.weight().unwrap().t().unwrap()).unwrap();
    let diff = common::abs_max(&(y.clone() - want).unwrap());
    assert!(diff < 1e-5, "{diff}");
    let g = y.sum_all().unwrap().backward().unwrap();
    assert!(g.get(extra.as_tensor()).is_some());
    // A bf16 base keeps f32 trainable rows and casts in forward.
    let wb = w.to_dtype(DType::BF16).unwrap();
    let trb = TokenRows::extend(&wb, first, new_rows).unwrap();
    assert_eq!(trb.extra.as_ref().unwrap().dtype(), DType::F32);
    assert_eq!(trb.embed(&ids).unwrap().dtype(), DType::BF16);
    // Bad splits are errors.
    assert!(TokenRows::extend(&w, 11, 12).is_err());
    assert!(TokenRows::extend(&w, 8, 8).is_err());
    let _unused: Option<Var> = None;
}
