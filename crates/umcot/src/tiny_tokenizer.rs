//! The tiny tokenizers' training text: LH-VLN-style instructions over the benchmark's rooms and
//! objects plus FantasyVLN's own prompt and reasoning phrases, and the `tiny` preset's tokenizer
//! trained on it (the BPE trainer itself is the model crate's,
//! [`qwen25vl::tokenizer::train_tiny_bpe`]).

use anyhow::{anyhow, bail, Context, Result};
use qwen25vl::tokenizer::QwenTokenizer;
use rand::{Rng, SeedableRng};

use crate::prompt::IMAGE_PLACEHOLDER;

/// Vocabulary of the `tiny` preset's tokenizer (before the FantasyVLN extension).
pub const TINY_VOCAB: usize = 1024;

static TRAINING_FORBIDDEN: std::sync::atomic::AtomicBool =
    std::sync::atomic::AtomicBool::new(false);

/// From now on [`tiny_tokenizer`] fails instead of answering (even from its cache): for tests
/// that show a checkpoint reloads from what it holds, without the in-process tokenizer.
#[doc(hidden)]
pub fn forbid_training() {
    TRAINING_FORBIDDEN.store(true, std::sync::atomic::Ordering::SeqCst);
}

/// The `tiny` preset's tokenizer: a byte-level BPE of [`TINY_VOCAB`] ids trained (deterministically,
/// once per process) on LH-VLN-style instructions plus the navigation prompt itself, so the fixed
/// prompt text costs few tokens and a CPU step stays cheap. The 600-id tokenizer of the parity
/// fixtures would spend ~450 tokens on the same prompt.
pub fn tiny_tokenizer() -> Result<QwenTokenizer> {
    if TRAINING_FORBIDDEN.load(std::sync::atomic::Ordering::SeqCst) {
        bail!("training the tiny tokenizer in-process is forbidden in this process");
    }
    static TOK: std::sync::OnceLock<std::result::Result<QwenTokenizer, String>> =
        std::sync::OnceLock::new();
    TOK.get_or_init(|| {
        let build = || -> Result<QwenTokenizer> {
            let mut corpus = instruction_corpus(lhvln::rooms::ROOM_OBJECTS_JSON, 4000, 0)?;
            let mut prompts = Vec::new();
            for mode in crate::Mode::ALL {
                for stops in 0..5 {
                    for history in [0, 1, 5, 20] {
                        let input = crate::PromptInput {
                            instruction: "",
                            history_count: history,
                            stop_count: stops,
                            window_size: 5,
                        };
                        prompts.push(
                            crate::build_user_prompt(mode, &input).replace(IMAGE_PLACEHOLDER, " "),
                        );
                    }
                }
            }
            // The prompt is a small share of the corpus; repeat it so its phrases get merges.
            for _ in 0..10 {
                corpus.extend(prompts.iter().cloned());
            }
            qwen25vl::tokenizer::train_tiny_bpe(&corpus, TINY_VOCAB)
        };
        build().map_err(|e| format!("{e:#}"))
    })
    .clone()
    .map_err(|e| anyhow::anyhow!("training the tiny tokenizer: {e}"))
}

/// A deterministic LH-VLN-like training corpus for the tiny tokenizers: multi-stage instructions
/// over the room types and objects of `room_objects.json` (the benchmark's,
/// [`lhvln::rooms::ROOM_OBJECTS_JSON`]), navigation prompts, action words and reasoning
/// phrases. `n` instructions are generated with `seed`. The shipped 600-id tokenizer
/// (`assets/tokenizer_tiny`) was trained on it (4000 instructions, seed 20260113).
pub fn instruction_corpus(room_objects_json: &str, n: usize, seed: u64) -> Result<Vec<String>> {
    let v: serde_json::Value =
        serde_json::from_str(room_objects_json).context("parsing room_objects.json")?;
    let rooms = v
        .get("rooms")
        .and_then(|r| r.as_object())
        .ok_or_else(|| anyhow!("room_objects.json: missing object field `rooms`"))?;
    let mut table: Vec<(String, Vec<String>)> = Vec::new();
    for (room, info) in rooms {
        let objs = info
            .get("objects")
            .and_then(|o| o.as_object())
            .ok_or_else(|| anyhow!("room_objects.json: room {room:?} has no `objects`"))?;
        let mut names: Vec<String> = objs.keys().cloned().collect();
        names.sort();
        table.push((room.to_lowercase(), names));
    }
    table.sort();
    if table.is_empty() {
        bail!("room_objects.json: `rooms` is empty");
    }
    let verbs = ["Find", "Go to", "Locate", "Walk to", "Move to", "Head to"];
    let links = [
        ", then",
        ", and then",
        ". After that,",
        ". Next,",
        " and finally",
    ];
    let carry = ["take", "bring", "carry", "move"];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut out = Vec::with_capacity(n + 64);
    for _ in 0..n {
        let stages = rng.random_range(2..=4usize);
        let mut s = String::new();
        for k in 0..stages {
            let (room, objs) = &table[rng.random_range(0..table.len())];
            let obj = if objs.is_empty() {
                "door".to_string()
            } else {
                objs[rng.random_range(0..objs.len())].clone()
            };
            if k == 0 {
                if rng.random_bool(0.3) {
                    s.push_str(&format!(
                        "Please {} the {obj} in the {room}",
                        carry[rng.random_range(0..carry.len())]
                    ));
                } else {
                    s.push_str(&format!(
                        "{} the {obj} in the {room}",
                        verbs[rng.random_range(0..verbs.len())]
                    ));
                }
            } else {
                s.push_str(&format!(
                    "{} {} the {obj} in the {room}",
                    links[rng.random_range(0..links.len())],
                    verbs[rng.random_range(0..verbs.len())].to_lowercase()
                ));
            }
        }
        s.push('.');
        out.push(s);
    }
    let fixed = [
        "You are a helpful assistant.",
        "You are an autonomous navigation robot. You will get a task with historical pictures and current pictures you see.",
        "Based on this information, you need to decide your next 5 actions, which could involve <|left|>, <|right|>, <|forward|>. If you finish your mission, output <|stop|>.",
        "Your historical pictures are: ",
        "Your current observations are left side: , front side: , right side: .",
        "Your mission is: ",
        "You have completed 0 subtasks. You have completed 1 subtask. You have completed 2 subtasks.",
        "Semantic Plan: Visual Description: Action Planning: Visual Imagination:",
        "The target is not visible yet, so I should turn left and move forward along the corridor.",
        "I can see the bed on the right side; I will turn right and walk forward until I reach it, then stop.",
        "forward left right stop turn move walk 0 1 2 3 4 5 6 7 8 9 10 20 30 60 90 meters degrees",
    ];
    for f in fixed {
        for _ in 0..8 {
            out.push(f.to_string());
        }
    }
    Ok(out)
}
