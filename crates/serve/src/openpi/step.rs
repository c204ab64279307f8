//! The request and reply of one policy step, shared by the WebSocket (msgpack) and `POST /act`
//! (JSON, images as base64 PNG), and the observation map a client sends.

use std::sync::Arc;

use anyhow::{bail, Context, Result};
use base64::Engine as _;
use image::RgbImage;
use lhvln::{Action, Views};
use rmpv::Value;

use super::{array_image, decode_ndarray, get, image_ndarray, text};

/// One policy step request (an observation and session control).
#[derive(Debug, Clone, Default)]
pub struct StepRequest {
    /// The instruction (needed to start a session).
    pub instruction: Option<String>,
    /// The three current views.
    pub images: Option<Arc<Views>>,
    /// The session to continue (or to start, with `reset`).
    pub session: Option<String>,
    /// Start the session afresh (a new episode).
    pub reset: bool,
    /// Stops taken so far in the episode (default: the session's own count).
    pub stop_count: Option<usize>,
    /// How many actions of the previous reply the client executed (default 1: one
    /// observation per action, exactly as `eval`).
    pub executed: Option<usize>,
}

fn opt_bool(v: Option<&Value>, key: &str) -> Result<bool> {
    match v {
        None | Some(Value::Nil) => Ok(false),
        Some(Value::Boolean(b)) => Ok(*b),
        Some(other) => bail!("\"{key}\" must be a bool, got {other}"),
    }
}

fn opt_count(v: Option<&Value>, key: &str) -> Result<Option<usize>> {
    match v {
        None | Some(Value::Nil) => Ok(None),
        Some(x) => {
            let n = x
                .as_u64()
                .with_context(|| format!("\"{key}\" must be an integer >= 0, got {x}"))?;
            anyhow::ensure!(n <= 1_000_000, "\"{key}\" = {n} is out of range");
            Ok(Some(n as usize))
        }
    }
}

fn opt_text(v: Option<&Value>, key: &str, max: usize) -> Result<Option<String>> {
    match v {
        None | Some(Value::Nil) => Ok(None),
        Some(x) => {
            let s = text(x).with_context(|| format!("\"{key}\" must be a string"))?;
            anyhow::ensure!(
                s.len() <= max,
                "\"{key}\" is {} bytes long (at most {max})",
                s.len()
            );
            Ok(Some(s.to_string()))
        }
    }
}

/// Longest instruction accepted, in bytes.
pub const MAX_INSTRUCTION: usize = 4096;
/// Longest session id accepted, in bytes.
pub const MAX_SESSION_ID: usize = 128;

fn check_session_id(s: &Option<String>) -> Result<()> {
    if let Some(id) = s {
        anyhow::ensure!(
            !id.is_empty()
                && id
                    .bytes()
                    .all(|b| b.is_ascii_alphanumeric() || b"-_.:".contains(&b)),
            "\"session\" {id:?} must be 1-{MAX_SESSION_ID} characters of A-Z a-z 0-9 - _ . :"
        );
    }
    Ok(())
}

impl StepRequest {
    /// Reads an observation map (msgpack, openpi encoding); images are `HxWx3` uint8 arrays
    /// with sides at most `max_side`.
    pub fn from_msgpack(v: &Value, max_side: usize) -> Result<StepRequest> {
        anyhow::ensure!(v.is_map(), "the observation must be a msgpack map, got {v}");
        let images = match get(v, "images") {
            None | Some(Value::Nil) => None,
            Some(m) => {
                anyhow::ensure!(m.is_map(), "\"images\" must be a map of left/front/right");
                let view = |name: &str| -> Result<RgbImage> {
                    let a = get(m, name)
                        .with_context(|| format!("\"images\" has no \"{name}\" view"))?;
                    let a = decode_ndarray(a)
                        .with_context(|| format!("images.{name}"))?
                        .with_context(|| {
                            format!("images.{name} is not a numpy array (openpi's __ndarray__ map)")
                        })?;
                    array_image(&a, max_side).with_context(|| format!("images.{name}"))
                };
                Some(Arc::new(Views {
                    left: view("left")?,
                    front: view("front")?,
                    right: view("right")?,
                }))
            }
        };
        let r = StepRequest {
            instruction: opt_text(get(v, "instruction"), "instruction", MAX_INSTRUCTION)?,
            images,
            session: opt_text(get(v, "session"), "session", MAX_SESSION_ID)?,
            reset: opt_bool(get(v, "reset"), "reset")?,
            stop_count: opt_count(get(v, "stop_count"), "stop_count")?,
            executed: opt_count(get(v, "executed"), "executed")?,
        };
        check_session_id(&r.session)?;
        Ok(r)
    }

    /// Reads a `POST /act` JSON body: the same fields, images as base64 PNG (or JPEG) strings.
    pub fn from_json(v: &serde_json::Value, max_side: usize) -> Result<StepRequest> {
        let obj = v.as_object().context("the body must be a JSON object")?;
        let s = |k: &str, max: usize| -> Result<Option<String>> {
            match obj.get(k) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(serde_json::Value::String(s)) => {
                    anyhow::ensure!(
                        s.len() <= max,
                        "\"{k}\" is {} bytes (at most {max})",
                        s.len()
                    );
                    Ok(Some(s.clone()))
                }
                Some(_) => bail!("\"{k}\" must be a string"),
            }
        };
        let n = |k: &str| -> Result<Option<usize>> {
            match obj.get(k) {
                None | Some(serde_json::Value::Null) => Ok(None),
                Some(x) => {
                    let n = x
                        .as_u64()
                        .with_context(|| format!("\"{k}\" must be an integer >= 0"))?;
                    anyhow::ensure!(n <= 1_000_000, "\"{k}\" = {n} is out of range");
                    Ok(Some(n as usize))
                }
            }
        };
        let reset = match obj.get("reset") {
            None | Some(serde_json::Value::Null) => false,
            Some(serde_json::Value::Bool(b)) => *b,
            Some(_) => bail!("\"reset\" must be a bool"),
        };
        let images = match obj.get("images") {
            None | Some(serde_json::Value::Null) => None,
            Some(m) => {
                let m = m
                    .as_object()
                    .context("\"images\" must be an object of left/front/right")?;
                let view = |name: &str| -> Result<RgbImage> {
                    let b64 = m
                        .get(name)
                        .and_then(|x| x.as_str())
                        .with_context(|| format!("images.{name}: a base64 PNG string is needed"))?;
                    decode_b64_image(b64, max_side).with_context(|| format!("images.{name}"))
                };
                Some(Arc::new(Views {
                    left: view("left")?,
                    front: view("front")?,
                    right: view("right")?,
                }))
            }
        };
        let r = StepRequest {
            instruction: s("instruction", MAX_INSTRUCTION)?,
            images,
            session: s("session", MAX_SESSION_ID)?,
            reset,
            stop_count: n("stop_count")?,
            executed: n("executed")?,
        };
        check_session_id(&r.session)?;
        Ok(r)
    }
}

/// Decodes a base64 PNG/JPEG, checking the declared size before decoding pixels.
pub fn decode_b64_image(b64: &str, max_side: usize) -> Result<RgbImage> {
    let b64 = b64
        .split_once("base64,")
        .map(|(_, rest)| rest)
        .unwrap_or(b64);
    let bytes = base64::engine::general_purpose::STANDARD
        .decode(b64.trim())
        .context("not valid base64")?;
    let reader = image::ImageReader::new(std::io::Cursor::new(&bytes))
        .with_guessed_format()
        .context("reading the image header")?;
    let (w, h) = reader
        .into_dimensions()
        .context("not a PNG or JPEG image")?;
    anyhow::ensure!(
        (1..=max_side as u32).contains(&w) && (1..=max_side as u32).contains(&h),
        "image of {w}x{h} pixels: each side must be 1..={max_side}"
    );
    let img = image::load_from_memory(&bytes).context("decoding the image")?;
    Ok(img.to_rgb8())
}

/// Encodes an image as base64 PNG (for clients and tests of `POST /act`).
pub fn encode_b64_png(img: &RgbImage) -> String {
    let mut bytes = Vec::new();
    img.write_to(
        &mut std::io::Cursor::new(&mut bytes),
        image::ImageFormat::Png,
    )
    .expect("PNG encoding of an RGB image");
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The answer to one step.
#[derive(Debug, Clone, PartialEq)]
pub struct StepReply {
    /// The action for this observation first, then those already decided after it (1-5, a
    /// `stop` is always last).
    pub actions: Vec<Action>,
    /// The session id (send it back to continue).
    pub session: String,
    /// Whether this step ran the model (else it took a planned action).
    pub model_call: bool,
    /// The stop count the prompt used.
    pub stop_count: usize,
    /// Explicit-CoT modes: the answer text of this step's model call.
    pub reasoning: Option<String>,
    /// Milliseconds of the policy step.
    pub infer_ms: f64,
    /// Milliseconds waiting for the policy.
    pub queue_ms: f64,
}

impl StepReply {
    /// The msgpack reply map.
    pub fn to_msgpack(&self) -> Value {
        let mut m = vec![
            (
                Value::from("actions"),
                Value::Array(self.actions.iter().map(|a| Value::from(a.name())).collect()),
            ),
            (Value::from("session"), Value::from(self.session.as_str())),
            (Value::from("model_call"), Value::Boolean(self.model_call)),
            (
                Value::from("stop_count"),
                Value::from(self.stop_count as u64),
            ),
            (
                Value::from("server_timing"),
                Value::Map(vec![
                    (Value::from("infer_ms"), Value::F64(self.infer_ms)),
                    (Value::from("queue_ms"), Value::F64(self.queue_ms)),
                ]),
            ),
        ];
        if let Some(r) = &self.reasoning {
            m.push((Value::from("reasoning"), Value::from(r.as_str())));
        }
        Value::Map(m)
    }

    /// The JSON reply object.
    pub fn to_json(&self) -> serde_json::Value {
        let mut v = serde_json::json!({
            "actions": self.actions.iter().map(|a| a.name()).collect::<Vec<_>>(),
            "session": self.session,
            "model_call": self.model_call,
            "stop_count": self.stop_count,
            "server_timing": {"infer_ms": self.infer_ms, "queue_ms": self.queue_ms},
        });
        if let Some(r) = &self.reasoning {
            v["reasoning"] = r.clone().into();
        }
        v
    }

    /// Reads a msgpack reply (the client side: tests and the bench).
    pub fn from_msgpack(v: &Value) -> Result<StepReply> {
        let actions = get(v, "actions")
            .and_then(|a| a.as_array())
            .context("the reply has no \"actions\" list")?
            .iter()
            .map(|a| {
                let name = text(a).context("an action is not a string")?;
                Ok(Action::from_name(name)?)
            })
            .collect::<Result<Vec<_>>>()?;
        let timing = get(v, "server_timing").context("no server_timing")?;
        let ms = |k: &str| get(timing, k).and_then(|x| x.as_f64()).unwrap_or(f64::NAN);
        Ok(StepReply {
            actions,
            session: get(v, "session")
                .and_then(text)
                .context("no session")?
                .to_string(),
            model_call: get(v, "model_call")
                .and_then(|x| x.as_bool())
                .unwrap_or(false),
            stop_count: get(v, "stop_count").and_then(|x| x.as_u64()).unwrap_or(0) as usize,
            reasoning: get(v, "reasoning").and_then(text).map(str::to_string),
            infer_ms: ms("infer_ms"),
            queue_ms: ms("queue_ms"),
        })
    }
}

/// A msgpack observation map as a client sends it (tests, the bench, examples).
pub fn observation(
    instruction: &str,
    views: &Views,
    session: Option<&str>,
    reset: bool,
    stop_count: Option<usize>,
) -> Value {
    let mut m = vec![
        (Value::from("instruction"), Value::from(instruction)),
        (
            Value::from("images"),
            Value::Map(vec![
                (Value::from("left"), image_ndarray(&views.left)),
                (Value::from("front"), image_ndarray(&views.front)),
                (Value::from("right"), image_ndarray(&views.right)),
            ]),
        ),
        (Value::from("reset"), Value::Boolean(reset)),
    ];
    if let Some(s) = session {
        m.push((Value::from("session"), Value::from(s)));
    }
    if let Some(n) = stop_count {
        m.push((Value::from("stop_count"), Value::from(n as u64)));
    }
    Value::Map(m)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::openpi::tests::views;
    use crate::openpi::{pack, unpack};

    #[test]
    fn an_observation_round_trips_and_bad_ones_are_named() {
        let v = observation("go", &views(), Some("s1"), true, Some(2));
        let r = StepRequest::from_msgpack(&unpack(&pack(&v)).unwrap(), 8).unwrap();
        assert_eq!(r.instruction.as_deref(), Some("go"));
        assert_eq!(r.session.as_deref(), Some("s1"));
        assert!(r.reset);
        assert_eq!(r.stop_count, Some(2));
        assert_eq!(r.images.unwrap().right, views().right);
        let e = StepRequest::from_msgpack(&v, 2).unwrap_err();
        assert!(format!("{e:#}").contains("1..=2"), "{e:#}");
        let bad = Value::Map(vec![(Value::from("session"), Value::from("../etc"))]);
        let e = StepRequest::from_msgpack(&bad, 8).unwrap_err();
        assert!(e.to_string().contains("session"), "{e}");
        assert!(unpack(b"\x92\x01").is_err());
    }

    #[test]
    fn json_images_are_base64_png() {
        let b64 = encode_b64_png(&views().left);
        assert_eq!(decode_b64_image(&b64, 8).unwrap(), views().left);
        let e = decode_b64_image(&b64, 3).unwrap_err();
        assert!(e.to_string().contains("4x3"), "{e}");
        let with_prefix = format!("data:image/png;base64,{b64}");
        assert!(decode_b64_image(&with_prefix, 8).is_ok());
    }

    #[test]
    fn replies_round_trip() {
        let r = StepReply {
            actions: vec![Action::MoveForward, Action::Stop],
            session: "s".into(),
            model_call: true,
            stop_count: 1,
            reasoning: Some("because".into()),
            infer_ms: 1.5,
            queue_ms: 0.25,
        };
        assert_eq!(
            StepReply::from_msgpack(&unpack(&pack(&r.to_msgpack())).unwrap()).unwrap(),
            r
        );
        assert_eq!(r.to_json()["actions"][0], "move_forward");
    }
}
