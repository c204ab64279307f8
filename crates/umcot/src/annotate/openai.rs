//! The `openai` annotator: any OpenAI-compatible chat-completions endpoint (Qwen-VL-Max in the
//! paper) with the annotation prompt, the slice's images as base64 PNG data URLs (<= 20 history
//! front views, then left, front, right) and the ground-truth actions.
//!
//! Blocking HTTP (ureq) with a per-request timeout; 429, 5xx and transport errors are retried
//! with exponential backoff (honouring `Retry-After` seconds); an answer that fails
//! [`validate_think_block`] is asked again, and after `max_attempts` the slice is recorded as
//! failed. The API key comes from the environment variable [`API_KEY_ENV`] (optional for local
//! servers). Concurrency and the resumable cache live in [`super::annotate_batch`].

use std::path::Path;
use std::time::Duration;

use base64::Engine;
use serde_json::{json, Value};

use super::{validate_think_block, AnnotateError, AnnotationInput, Annotator};
use crate::prompt::render_actions;

/// Environment variable holding the API key (sent as `Authorization: Bearer <key>`).
pub const API_KEY_ENV: &str = "FANTASYVLN_API_KEY";

/// The system prompt: the paper's annotation task, asking for the four sections.
pub const ANNOTATION_PROMPT: &str = "You are annotating the reasoning of an expert robot in a long-horizon vision-language navigation task. \
You get the task instruction, the robot's historical front-view pictures of the current subtask (oldest first), its current left, front and right pictures, \
how many subtasks it has already finished (each finished subtask ended with a stop), and the ground-truth next actions it actually took \
(<|forward|> = move 0.25 m forward, <|left|> / <|right|> = turn 30 degrees, <|stop|> = the current target is reached). \
Write the reasoning that leads to exactly these actions, in English, as one block <think>...</think> with four sections in this order:\n\
Semantic Plan: decompose the instruction into subtasks (milestones), say which are done and which one is current.\n\
Visual Description: describe what the historical and current pictures show that matters for the done and upcoming subtasks (rooms, landmarks, the target if visible and where).\n\
Action Planning: state the next actions in words and why they are right.\n\
Visual Imagination: describe what the robot will see after these actions.\n\
Do not write action tokens such as <|forward|>, do not write an <answer> block, and output nothing outside <think>...</think>.";

/// Settings of the `openai` annotator.
#[derive(Clone)]
pub struct OpenAiConfig {
    /// Base URL (`http://host:port/v1`) or the full `.../chat/completions` URL.
    pub endpoint: String,
    /// Model name (e.g. `qwen-vl-max`).
    pub model: String,
    /// API key; `None` sends no `Authorization` header.
    pub api_key: Option<String>,
    /// Per-request timeout.
    pub timeout: Duration,
    /// Attempts per slice (transient errors and invalid answers both count).
    pub max_attempts: u32,
    /// First backoff delay; doubled after each retry.
    pub backoff: Duration,
    /// Upper bound of one backoff delay.
    pub max_backoff: Duration,
    /// Sampling temperature.
    pub temperature: f64,
}

/// Shows every field but the API key, which is only said to be set or not.
impl std::fmt::Debug for OpenAiConfig {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("OpenAiConfig")
            .field("endpoint", &self.endpoint)
            .field("model", &self.model)
            .field("api_key", &self.api_key.as_ref().map(|_| "<redacted>"))
            .field("timeout", &self.timeout)
            .field("max_attempts", &self.max_attempts)
            .field("backoff", &self.backoff)
            .field("max_backoff", &self.max_backoff)
            .field("temperature", &self.temperature)
            .finish()
    }
}

impl OpenAiConfig {
    /// Defaults for `endpoint` and `model`, the key read from [`API_KEY_ENV`].
    pub fn new(endpoint: &str, model: &str) -> OpenAiConfig {
        OpenAiConfig {
            endpoint: endpoint.to_string(),
            model: model.to_string(),
            api_key: std::env::var(API_KEY_ENV).ok().filter(|k| !k.is_empty()),
            timeout: Duration::from_secs(120),
            max_attempts: 4,
            backoff: Duration::from_millis(1000),
            max_backoff: Duration::from_secs(30),
            temperature: 0.2,
        }
    }

    /// The chat-completions URL.
    pub fn url(&self) -> String {
        let e = self.endpoint.trim_end_matches('/');
        if e.ends_with("/chat/completions") {
            e.to_string()
        } else {
            format!("{e}/chat/completions")
        }
    }
}

/// The `openai` annotator.
pub struct OpenAiAnnotator {
    cfg: OpenAiConfig,
    agent: ureq::Agent,
}

fn data_url(path: &Path) -> Result<String, AnnotateError> {
    let bytes = std::fs::read(path)
        .map_err(|e| AnnotateError::Fatal(format!("reading {}: {e}", path.display())))?;
    Ok(format!(
        "data:image/png;base64,{}",
        base64::engine::general_purpose::STANDARD.encode(bytes)
    ))
}

impl OpenAiAnnotator {
    /// Builds the annotator (no request is made).
    pub fn new(cfg: OpenAiConfig) -> OpenAiAnnotator {
        let agent: ureq::Agent = ureq::Agent::config_builder()
            .timeout_global(Some(cfg.timeout))
            .http_status_as_error(false)
            .build()
            .into();
        OpenAiAnnotator { cfg, agent }
    }

    /// The request body for one slice.
    pub fn request_body(&self, inp: &AnnotationInput) -> Result<Value, AnnotateError> {
        let mut content = vec![json!({"type": "text", "text": format!(
            "Task instruction: {}\nSubtasks finished so far: {}\nHistorical front-view pictures ({}, oldest first):",
            inp.instruction, inp.stop_count, inp.history.len().min(20)
        )})];
        let skip = inp.history.len().saturating_sub(20);
        for p in &inp.history[skip..] {
            content.push(json!({"type": "image_url", "image_url": {"url": data_url(p)?}}));
        }
        for (name, p) in ["left", "front", "right"].iter().zip(&inp.current) {
            content.push(json!({"type": "text", "text": format!("Current {name} view:")}));
            content.push(json!({"type": "image_url", "image_url": {"url": data_url(p)?}}));
        }
        content.push(json!({"type": "text", "text": format!(
            "Ground-truth next actions: {}\nWrite the <think> block now.",
            render_actions(&inp.actions)
        )}));
        Ok(json!({
            "model": self.cfg.model,
            "temperature": self.cfg.temperature,
            "messages": [
                {"role": "system", "content": ANNOTATION_PROMPT},
                {"role": "user", "content": content},
            ],
        }))
    }

    /// One HTTP round trip; returns the assistant text.
    fn call(&self, body: &Value) -> Result<String, (AnnotateError, Option<Duration>)> {
        let mut req = self
            .agent
            .post(self.cfg.url())
            .header("Content-Type", "application/json");
        if let Some(k) = &self.cfg.api_key {
            req = req.header("Authorization", format!("Bearer {k}"));
        }
        // A byte body is sent with a Content-Length (some servers refuse chunked uploads).
        let bytes = serde_json::to_vec(body).expect("a JSON value serializes");
        let mut resp = match req.send(&bytes[..]) {
            Ok(r) => r,
            Err(e) => {
                return Err((
                    AnnotateError::Transient(format!("request failed: {e}")),
                    None,
                ))
            }
        };
        let status = resp.status().as_u16();
        let retry_after = resp
            .headers()
            .get("retry-after")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok())
            .map(Duration::from_secs);
        let text = resp.body_mut().read_to_string().map_err(|e| {
            (
                AnnotateError::Transient(format!("reading the response: {e}")),
                None,
            )
        })?;
        if status == 429 || (500..600).contains(&status) {
            return Err((
                AnnotateError::Transient(format!("HTTP {status}: {}", truncate(&text, 200))),
                retry_after,
            ));
        }
        if !(200..300).contains(&status) {
            return Err((
                AnnotateError::Fatal(format!("HTTP {status}: {}", truncate(&text, 300))),
                None,
            ));
        }
        let v: Value = serde_json::from_str(&text).map_err(|e| {
            (
                AnnotateError::Invalid(format!(
                    "response is not JSON ({e}): {}",
                    truncate(&text, 200)
                )),
                None,
            )
        })?;
        v.pointer("/choices/0/message/content")
            .and_then(|c| c.as_str())
            .map(str::to_string)
            .ok_or_else(|| {
                (
                    AnnotateError::Invalid(format!(
                        "response has no choices[0].message.content: {}",
                        truncate(&text, 200)
                    )),
                    None,
                )
            })
    }
}

fn truncate(s: &str, n: usize) -> String {
    if s.len() <= n {
        s.to_string()
    } else {
        let mut end = n;
        while !s.is_char_boundary(end) {
            end -= 1;
        }
        format!("{}...", &s[..end])
    }
}

impl Annotator for OpenAiAnnotator {
    fn id(&self) -> String {
        format!("openai:{}", self.cfg.model)
    }

    fn annotate(&self, input: &AnnotationInput) -> Result<String, AnnotateError> {
        let body = self.request_body(input)?;
        let mut delay = self.cfg.backoff;
        let mut last = AnnotateError::Fatal("no attempt made".into());
        for attempt in 1..=self.cfg.max_attempts.max(1) {
            let wait = match self.call(&body) {
                Ok(text) => match validate_think_block(&text) {
                    Ok(t) => return Ok(t),
                    Err(why) => {
                        last = AnnotateError::Invalid(format!("{why}: {}", truncate(&text, 200)));
                        None
                    }
                },
                Err((e @ AnnotateError::Fatal(_), _)) => return Err(e),
                Err((e, retry_after)) => {
                    last = e;
                    retry_after
                }
            };
            if attempt < self.cfg.max_attempts {
                let d = wait.unwrap_or(delay).min(self.cfg.max_backoff);
                tracing::debug!(
                    "slice {}: attempt {attempt} failed ({last}); retrying in {d:?}",
                    input.slice_id
                );
                std::thread::sleep(d);
                delay = (delay * 2).min(self.cfg.max_backoff);
            }
        }
        Err(match last {
            AnnotateError::Invalid(m) => {
                AnnotateError::Invalid(format!("{m} (after {} attempts)", self.cfg.max_attempts))
            }
            AnnotateError::Transient(m) => {
                AnnotateError::Transient(format!("{m} (after {} attempts)", self.cfg.max_attempts))
            }
            f => f,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn debug_never_shows_the_api_key() {
        let mut c = OpenAiConfig::new("http://127.0.0.1:1/v1", "m");
        c.api_key = Some("sk-secret-123".into());
        let shown = format!("{c:?}");
        assert!(
            !shown.contains("sk-secret-123") && shown.contains("<redacted>"),
            "{shown}"
        );
    }
}
