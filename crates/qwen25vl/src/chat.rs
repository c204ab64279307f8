//! The Qwen2.5-VL chat template and its tokenisation, with image placeholders expanded to the
//! merged token count and a mask of the answer (assistant) tokens for the loss.
//!
//! Template (instruct models): if the first message is not a system message,
//! `<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n` is prepended; every message is
//! `<|im_start|>{role}\n{content}<|im_end|>\n`; an image part is
//! `<|vision_start|><|image_pad|>×n<|vision_end|>` with `n = t·h·w / merge²` from the image's
//! `image_grid_thw` (the processor's expansion); the generation prompt is `<|im_start|>assistant\n`.
//! Answer tokens (loss mask) are the content of assistant messages and their closing
//! `<|im_end|>`, as ms-swift and LLaMA-Factory supervise them; the `\n` after it is not.

use anyhow::{bail, Context};

use crate::tokenizer::{
    QwenTokenizer, IMAGE_PAD, IM_END, IM_START, VIDEO_PAD, VISION_END, VISION_START,
};

/// The default system prompt of the template.
pub const DEFAULT_SYSTEM: &str = "You are a helpful assistant.";

/// Label value ignored by the loss (as `ignore_index` in transformers).
pub const IGNORE_INDEX: i64 = -100;

/// The role of a chat message.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// `system`.
    System,
    /// `user`.
    User,
    /// `assistant`.
    Assistant,
}

impl Role {
    /// The role name written in the template.
    pub fn as_str(&self) -> &'static str {
        match self {
            Role::System => "system",
            Role::User => "user",
            Role::Assistant => "assistant",
        }
    }
}

/// One part of a message.
#[derive(Debug, Clone, PartialEq)]
pub enum Part {
    /// Text (may contain special tokens such as `<think>`, recognised by the tokenizer).
    Text(String),
    /// An image that becomes `merged_tokens` `<|image_pad|>` tokens (`t·h·w / 4` for merge 2).
    Image {
        /// Number of merged vision tokens of this image.
        merged_tokens: usize,
    },
    /// A video (`<|video_pad|>` × `merged_tokens`).
    Video {
        /// Number of merged vision tokens of this video.
        merged_tokens: usize,
    },
}

impl Part {
    /// A text part.
    pub fn text(s: impl Into<String>) -> Self {
        Part::Text(s.into())
    }

    /// An image part from its `image_grid_thw` row and the spatial merge size.
    pub fn image_from_grid(grid_thw: [usize; 3], merge_size: usize) -> anyhow::Result<Self> {
        Ok(Part::Image {
            merged_tokens: merged_tokens(grid_thw, merge_size)?,
        })
    }
}

/// Merged token count `t·h·w / merge²` of a grid; errors when not divisible.
pub fn merged_tokens(grid_thw: [usize; 3], merge_size: usize) -> anyhow::Result<usize> {
    let [t, h, w] = grid_thw;
    let m2 = merge_size * merge_size;
    if m2 == 0 || h % merge_size != 0 || w % merge_size != 0 {
        bail!("image grid {grid_thw:?} is not divisible by merge size {merge_size}");
    }
    Ok(t * h * w / m2)
}

/// A chat message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    /// Who speaks.
    pub role: Role,
    /// The content parts, in order.
    pub parts: Vec<Part>,
}

impl Message {
    /// A message with arbitrary parts.
    pub fn new(role: Role, parts: Vec<Part>) -> Self {
        Self { role, parts }
    }

    /// A text-only message.
    pub fn text(role: Role, text: impl Into<String>) -> Self {
        Self {
            role,
            parts: vec![Part::Text(text.into())],
        }
    }
}

/// Template options.
#[derive(Debug, Clone, PartialEq)]
pub struct ChatOptions {
    /// Append `<|im_start|>assistant\n` (for generation).
    pub add_generation_prompt: bool,
    /// Prefix each image with `Picture k: ` (the template's `add_vision_id`).
    pub add_vision_id: bool,
    /// System prompt used when the first message is not a system message (`None`: no system).
    pub default_system: Option<String>,
}

impl Default for ChatOptions {
    fn default() -> Self {
        Self {
            add_generation_prompt: false,
            add_vision_id: false,
            default_system: Some(DEFAULT_SYSTEM.into()),
        }
    }
}

/// A tokenised conversation.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Encoded {
    /// Token ids.
    pub input_ids: Vec<u32>,
    /// `true` for answer tokens (assistant content and its `<|im_end|>`).
    pub answer_mask: Vec<bool>,
}

impl Encoded {
    /// Labels for a causal-LM loss: the id where `answer_mask`, else [`IGNORE_INDEX`]
    /// (unshifted, as transformers' `labels`).
    pub fn labels(&self) -> Vec<i64> {
        self.input_ids
            .iter()
            .zip(&self.answer_mask)
            .map(|(&id, &m)| if m { id as i64 } else { IGNORE_INDEX })
            .collect()
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.input_ids.len()
    }

    /// Whether there are no tokens.
    pub fn is_empty(&self) -> bool {
        self.input_ids.is_empty()
    }

    fn push_text(&mut self, tok: &QwenTokenizer, text: &str, answer: bool) -> anyhow::Result<()> {
        self.push_segment(tok, text, if answer { Some(0) } else { None })
    }

    /// Tokenises one segment (text between special tokens of the template); tokens ending after
    /// byte `answer_from` are answer tokens (`None`: none are).
    fn push_segment(
        &mut self,
        tok: &QwenTokenizer,
        text: &str,
        answer_from: Option<usize>,
    ) -> anyhow::Result<()> {
        if text.is_empty() {
            return Ok(());
        }
        match answer_from {
            None => {
                let ids = tok.encode(text)?;
                self.answer_mask
                    .extend(std::iter::repeat_n(false, ids.len()));
                self.input_ids.extend(ids);
            }
            Some(from) => {
                let (ids, offsets) = tok.encode_with_offsets(text)?;
                self.answer_mask
                    .extend(offsets.iter().map(|&(_, end)| end > from));
                self.input_ids.extend(ids);
            }
        }
        Ok(())
    }

    fn push_id(&mut self, id: u32, n: usize, answer: bool) {
        self.input_ids.extend(std::iter::repeat_n(id, n));
        self.answer_mask.extend(std::iter::repeat_n(answer, n));
    }
}

/// The default system prompt the template inserts: `opts`' one, unless the conversation already
/// opens with a system message.
fn default_system<'a>(messages: &[Message], opts: &'a ChatOptions) -> Option<&'a str> {
    let opens_with_system = messages.first().is_some_and(|m| m.role == Role::System);
    opts.default_system
        .as_deref()
        .filter(|_| !opens_with_system)
}

/// Renders the template as text with one `<|image_pad|>` per image (as `apply_chat_template`
/// does, before the processor's expansion).
pub fn render(messages: &[Message], opts: &ChatOptions) -> String {
    let mut s = String::new();
    let mut image_count = 0usize;
    if let Some(sys) = default_system(messages, opts) {
        s.push_str(&format!("{IM_START}system\n{sys}{IM_END}\n"));
    }
    for m in messages {
        s.push_str(&format!("{IM_START}{}\n", m.role.as_str()));
        for p in &m.parts {
            match p {
                Part::Text(t) => s.push_str(t),
                Part::Image { .. } => {
                    image_count += 1;
                    if opts.add_vision_id {
                        s.push_str(&format!("Picture {image_count}: "));
                    }
                    s.push_str(&format!("{VISION_START}{IMAGE_PAD}{VISION_END}"));
                }
                Part::Video { .. } => s.push_str(&format!("{VISION_START}{VIDEO_PAD}{VISION_END}")),
            }
        }
        s.push_str(&format!("{IM_END}\n"));
    }
    if opts.add_generation_prompt {
        s.push_str(&format!("{IM_START}assistant\n"));
    }
    s
}

/// Tokenises a conversation through the template, expanding each image to its merged token
/// count, and marks the answer tokens. Equal to tokenising [`render`]'s text after replacing
/// every `<|image_pad|>` by `n` copies (special tokens split the text the same way).
pub fn encode(
    tok: &QwenTokenizer,
    messages: &[Message],
    opts: &ChatOptions,
) -> anyhow::Result<Encoded> {
    let sp = tok.specials();
    let mut e = Encoded {
        input_ids: Vec::new(),
        answer_mask: Vec::new(),
    };
    let mut image_count = 0usize;
    if let Some(sys) = default_system(messages, opts) {
        e.push_id(sp.im_start, 1, false);
        e.push_text(tok, &format!("system\n{sys}"), false)?;
        e.push_id(sp.im_end, 1, false);
        e.push_text(tok, "\n", false)?;
    }
    for (mi, m) in messages.iter().enumerate() {
        let answer = m.role == Role::Assistant;
        e.push_id(sp.im_start, 1, false);
        // The role header and the text up to the first image form one tokeniser segment, as in
        // the rendered template; in assistant messages only the bytes after the header are answer.
        let mut pending = format!("{}\n", m.role.as_str());
        let mut answer_from = answer.then_some(pending.len());
        for p in &m.parts {
            match p {
                Part::Text(t) => pending.push_str(t),
                Part::Image { merged_tokens } | Part::Video { merged_tokens } => {
                    if answer {
                        bail!("message {mi}: images in assistant messages are not supported");
                    }
                    if *merged_tokens == 0 {
                        bail!("message {mi}: an image with 0 merged tokens");
                    }
                    if matches!(p, Part::Image { .. }) {
                        image_count += 1;
                        if opts.add_vision_id {
                            pending.push_str(&format!("Picture {image_count}: "));
                        }
                    }
                    e.push_segment(tok, &pending, answer_from)?;
                    pending.clear();
                    answer_from = answer.then_some(0);
                    let pad = if matches!(p, Part::Image { .. }) {
                        sp.image_pad
                    } else {
                        sp.video_pad
                    };
                    e.push_id(sp.vision_start, 1, false);
                    e.push_id(pad, *merged_tokens, false);
                    e.push_id(sp.vision_end, 1, false);
                }
            }
        }
        e.push_segment(tok, &pending, answer_from)
            .with_context(|| format!("message {mi}"))?;
        e.push_id(sp.im_end, 1, answer);
        e.push_text(tok, "\n", false)?;
    }
    if opts.add_generation_prompt {
        e.push_id(sp.im_start, 1, false);
        e.push_text(tok, "assistant\n", false)?;
    }
    Ok(e)
}

/// Encodes a training sample: `prompt` messages (system/user) followed by one assistant answer,
/// returning ids and the answer mask. `answer` may hold special tokens (`<think>`, `<|3|>`, ...).
pub fn encode_sample(
    tok: &QwenTokenizer,
    prompt: &[Message],
    answer: &str,
    opts: &ChatOptions,
) -> anyhow::Result<Encoded> {
    let mut msgs = prompt.to_vec();
    if msgs.iter().any(|m| m.role == Role::Assistant) {
        bail!("the prompt of a training sample must not contain assistant messages");
    }
    msgs.push(Message::text(Role::Assistant, answer));
    let opts = ChatOptions {
        add_generation_prompt: false,
        ..opts.clone()
    };
    encode(tok, &msgs, &opts)
}

/// Encodes a generation prompt (the template with `<|im_start|>assistant\n` appended).
pub fn encode_prompt(
    tok: &QwenTokenizer,
    prompt: &[Message],
    opts: &ChatOptions,
) -> anyhow::Result<Vec<u32>> {
    let opts = ChatOptions {
        add_generation_prompt: true,
        ..opts.clone()
    };
    Ok(encode(tok, prompt, &opts)?.input_ids)
}
