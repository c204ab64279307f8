//! The explicit chain of thought of a policy's calls, as its results records carry it
//! (`cot_calls: [{"step": k, "text": "<think>..</think><var>..</var><answer>..</answer>"}]`):
//! the reasoning text, the VAR tokens of each imagined future view, the actions answered, and
//! the [`Imagination`] hook that decodes those tokens into images.

use image::RgbImage;
use lhvln::EpisodeRecord;
use serde_json::Value;

/// Turns the VAR tokens of one imagined view into an image (the report itself holds no model:
/// the caller supplies the tokenizer's decoder). An error says why the tokens cannot be decoded
/// and is shown in place of the image.
pub trait Imagination {
    /// Decodes one view's tokens (the kept scales, concatenated, coarsest first).
    fn decode(&self, tokens: &[u32]) -> anyhow::Result<RgbImage>;
}

/// One model call of an explicit CoT mode.
#[derive(Debug, Clone, PartialEq)]
pub struct CotCall {
    /// Index of the action the call decided first (the state it saw).
    pub step: usize,
    /// The reasoning inside `<think>..</think>` (empty when the mode has none).
    pub think: String,
    /// One token list per `<var>..</var>` (the imagined future front views, in order).
    pub imagined: Vec<Vec<u32>>,
    /// The action tokens of the `<answer>`, as written (`forward`, `left`, ...).
    pub answer: Vec<String>,
}

/// The text between the first `open` and the next `close` (to the end when unclosed).
fn between<'a>(text: &'a str, open: &str, close: &str) -> Option<&'a str> {
    let a = text.find(open)? + open.len();
    let rest = &text[a..];
    Some(rest.find(close).map_or(rest, |b| &rest[..b]))
}

/// The `<|x|>` entries of `s`, in order.
fn tokens(s: &str) -> Vec<&str> {
    let mut out = Vec::new();
    let mut rest = s;
    while let Some(a) = rest.find("<|") {
        let after = &rest[a + 2..];
        let Some(b) = after.find("|>") else { break };
        out.push(&after[..b]);
        rest = &after[b + 2..];
    }
    out
}

/// Parses one call's generated text.
pub fn parse_call(step: usize, text: &str) -> CotCall {
    let think = between(text, "<think>", "</think>")
        .unwrap_or("")
        .trim()
        .to_string();
    let mut imagined = Vec::new();
    let mut rest = text;
    while let Some(a) = rest.find("<var>") {
        let body_start = a + "<var>".len();
        let end = rest[body_start..]
            .find("</var>")
            .map_or(rest.len(), |b| body_start + b);
        let ids: Vec<u32> = tokens(&rest[body_start..end])
            .into_iter()
            .filter_map(|t| t.parse().ok())
            .collect();
        if !ids.is_empty() {
            imagined.push(ids);
        }
        rest = &rest[(end + "</var>".len()).min(rest.len())..];
    }
    let answer = between(text, "<answer>", "</answer>")
        .map(|a| tokens(a).into_iter().map(str::to_string).collect())
        .unwrap_or_default();
    CotCall {
        step,
        think,
        imagined,
        answer,
    }
}

/// The calls a record carries (none for non-CoT agents); a malformed entry is an error naming
/// the episode and the entry.
pub fn calls(r: &EpisodeRecord) -> anyhow::Result<Vec<CotCall>> {
    let Some(list) = r.extra.get("cot_calls") else {
        return Ok(Vec::new());
    };
    let list = list.as_array().ok_or_else(|| {
        anyhow::anyhow!("episode {:?}: field \"cot_calls\" is not a list", r.episode)
    })?;
    list.iter()
        .enumerate()
        .map(|(i, c)| {
            let step = c.get("step").and_then(Value::as_u64);
            let text = c.get("text").and_then(Value::as_str);
            match (step, text) {
                (Some(s), Some(t)) => Ok(parse_call(s as usize, t)),
                _ => anyhow::bail!(
                    "episode {:?}: field \"cot_calls\" entry {i} needs \"step\" (a number) and \"text\" (a string): {c}",
                    r.episode
                ),
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_think_var_and_answer() {
        let c = parse_call(
            7,
            "<think>The sofa is ahead.</think><var><|1|><|22|></var><var><|3|></var><answer><|forward|><|stop|></answer>",
        );
        assert_eq!(c.step, 7);
        assert_eq!(c.think, "The sofa is ahead.");
        assert_eq!(c.imagined, vec![vec![1, 22], vec![3]]);
        assert_eq!(c.answer, ["forward", "stop"]);
        let empty = parse_call(0, "<think></think><var></var><answer><|left|>");
        assert!(empty.think.is_empty() && empty.imagined.is_empty());
        assert_eq!(empty.answer, ["left"]);
    }

    #[test]
    fn reads_calls_from_a_record_and_names_bad_entries() {
        let mut r = crate::testing::record(&[false], lhvln::Robot::Spot);
        r.episode = "ep".into();
        assert!(calls(&r).unwrap().is_empty());
        r.extra.insert(
            "cot_calls".into(),
            serde_json::json!([{"step": 0, "text": "<think>x</think>"}, {"step": "1"}]),
        );
        let e = format!("{:#}", calls(&r).unwrap_err());
        assert!(e.contains("\"ep\"") && e.contains("entry 1"), "{e}");
    }
}
