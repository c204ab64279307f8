//! The server over loopback with a scripted policy: openpi framing, `/act`, sessions and their
//! reset, and the limits (oversized body and image, too many sessions, idle timeout, busy,
//! wrong API key), each refused with a clear error while the server keeps serving others.

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Result;
use futures_util::{SinkExt, StreamExt};
use image::RgbImage;
use lhvln::{Action, Views};
use rmpv::Value;
use serve::openpi::{self, encode_b64_png, get, observation, pack, unpack, StepReply};
use serve::{Decision, Engine, Limits, Policy, ServerConfig};
use tokio_tungstenite::tungstenite::client::IntoClientRequest;
use tokio_tungstenite::tungstenite::Message;

/// Counts steps per session; `slow` in the instruction makes a step take 300 ms.
struct Scripted;

struct Count {
    instruction: String,
    steps: usize,
}

impl Policy for Scripted {
    type Session = Count;
    fn start(&mut self, _id: &str, instruction: &str) -> Result<Count> {
        Ok(Count {
            instruction: instruction.into(),
            steps: 0,
        })
    }
    fn instruction(s: &Count) -> &str {
        &s.instruction
    }
    fn step(
        &mut self,
        s: &mut Count,
        _views: Arc<Views>,
        stop_count: Option<usize>,
        _executed: usize,
    ) -> Result<Decision> {
        if s.instruction.contains("slow") {
            std::thread::sleep(Duration::from_millis(300));
        }
        anyhow::ensure!(
            !s.instruction.contains("fail"),
            "the policy failed on purpose"
        );
        s.steps += 1;
        Ok(Decision {
            actions: vec![Action::MoveForward, Action::TurnLeft],
            model_call: true,
            stop_count: stop_count.unwrap_or(0),
            reasoning: Some(format!("step {}", s.steps)),
        })
    }
}

fn views(side: u32) -> Views {
    let f = |c: u8| RgbImage::from_fn(side, side, |x, y| image::Rgb([c, x as u8, y as u8]));
    Views {
        left: f(1),
        front: f(2),
        right: f(3),
    }
}

fn start(limits: Limits, api_key: Option<&str>) -> serve::Running {
    let engine = Engine::start(|| Ok(Scripted), limits).unwrap();
    serve::spawn(
        "127.0.0.1:0",
        engine,
        ServerConfig {
            api_key: api_key.map(str::to_string),
            metadata: serde_json::json!({"model": "scripted", "max_actions_per_call": 5}),
            handle_signals: false,
        },
    )
    .unwrap()
}

type Ws =
    tokio_tungstenite::WebSocketStream<tokio_tungstenite::MaybeTlsStream<tokio::net::TcpStream>>;

async fn connect(addr: SocketAddr, key: Option<&str>) -> Result<(Ws, Value)> {
    let mut req = format!("ws://{addr}").into_client_request()?;
    if let Some(k) = key {
        req.headers_mut()
            .insert("authorization", format!("Api-Key {k}").parse()?);
    }
    let (mut ws, _) = tokio_tungstenite::connect_async(req).await?;
    let meta = match ws.next().await.unwrap()? {
        Message::Binary(b) => unpack(&b)?,
        other => anyhow::bail!("the first frame is not binary: {other:?}"),
    };
    Ok((ws, meta))
}

enum Reply {
    Ok(StepReply),
    Err(String),
}

async fn send(ws: &mut Ws, v: &Value) -> Reply {
    send_bytes(ws, pack(v)).await
}

async fn send_bytes(ws: &mut Ws, bytes: Vec<u8>) -> Reply {
    ws.send(Message::Binary(bytes.into())).await.unwrap();
    match ws.next().await.unwrap().unwrap() {
        Message::Binary(b) => Reply::Ok(StepReply::from_msgpack(&unpack(&b).unwrap()).unwrap()),
        Message::Text(t) => Reply::Err(t.to_string()),
        other => panic!("unexpected frame {other:?}"),
    }
}

fn ok(r: Reply) -> StepReply {
    match r {
        Reply::Ok(r) => r,
        Reply::Err(e) => panic!("error frame: {e}"),
    }
}

fn err(r: Reply) -> String {
    match r {
        Reply::Ok(r) => panic!("expected an error, got {r:?}"),
        Reply::Err(e) => e,
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap()
}

#[test]
fn openpi_framing_metadata_then_msgpack_replies_and_errors_as_text() {
    let server = start(Limits::default(), None);
    rt().block_on(async {
        let (mut ws, meta) = connect(server.addr, None).await.unwrap();
        assert_eq!(
            get(&meta, "model").and_then(|m| m.as_str()),
            Some("scripted")
        );
        // The connection's own session (no `session` field), as openpi-client sends it.
        let v = views(8);
        let r = ok(send(
            &mut ws,
            &observation("go to the sofa", &v, None, false, Some(1)),
        )
        .await);
        assert_eq!(r.actions, vec![Action::MoveForward, Action::TurnLeft]);
        assert_eq!(r.stop_count, 1);
        assert!(r.infer_ms >= 0.0 && r.queue_ms >= 0.0);
        assert_eq!(r.reasoning.as_deref(), Some("step 1"));
        let own = r.session.clone();
        let r = ok(send(
            &mut ws,
            &observation("go to the sofa", &v, None, false, None),
        )
        .await);
        assert_eq!(
            (r.session.as_str(), r.reasoning.as_deref()),
            (own.as_str(), Some("step 2"))
        );
        // The raw reply is a msgpack map with server_timing, as openpi clients read it.
        ws.send(Message::Binary(
            pack(&observation("go to the sofa", &v, None, false, None)).into(),
        ))
        .await
        .unwrap();
        let Message::Binary(raw) = ws.next().await.unwrap().unwrap() else {
            panic!("binary reply expected")
        };
        let raw = unpack(&raw).unwrap();
        assert!(get(get(&raw, "server_timing").unwrap(), "infer_ms").is_some());
        // Garbage, a text frame, a missing view, a bad dtype: text-frame errors, then it goes on.
        let e = err(send_bytes(&mut ws, b"\xc1\xc1".to_vec()).await);
        assert!(e.starts_with("bad_request") && e.contains("msgpack"), "{e}");
        ws.send(Message::Text("hello".into())).await.unwrap();
        let Message::Text(e) = ws.next().await.unwrap().unwrap() else {
            panic!("text error expected")
        };
        assert!(e.contains("binary msgpack"), "{e}");
        let mut bad = observation("go", &v, None, false, None);
        if let Value::Map(m) = &mut bad {
            let images = m
                .iter_mut()
                .find(|(k, _)| k.as_str() == Some("images"))
                .unwrap();
            images.1 = Value::Map(vec![(Value::from("left"), openpi::image_ndarray(&v.left))]);
        }
        let e = err(send(&mut ws, &bad).await);
        assert!(e.contains("\"front\""), "{e}");
        let mut bad = observation("go", &v, None, false, None);
        let arr = openpi::ndarray(vec![0; 8 * 8 * 3 * 4], "<f4", &[8, 8, 3]);
        if let Value::Map(m) = &mut bad {
            let images = m
                .iter_mut()
                .find(|(k, _)| k.as_str() == Some("images"))
                .unwrap();
            images.1 = Value::Map(vec![
                (Value::from("left"), arr.clone()),
                (Value::from("front"), arr.clone()),
                (Value::from("right"), arr),
            ]);
        }
        let e = err(send(&mut ws, &bad).await);
        assert!(e.contains("uint8"), "{e}");
        let r = ok(send(
            &mut ws,
            &observation("go to the sofa", &v, None, false, None),
        )
        .await);
        assert_eq!(r.reasoning.as_deref(), Some("step 4"));
        // A policy failure is an error frame too; the connection stays.
        let e = err(send(&mut ws, &observation("fail now", &v, Some("f"), true, None)).await);
        assert!(
            e.starts_with("policy_error") && e.contains("on purpose"),
            "{e}"
        );
        ok(send(
            &mut ws,
            &observation("go to the sofa", &v, None, false, None),
        )
        .await);
    });
    // GET / without an upgrade says what the port is; /healthz answers OK.
    let body = http_get(server.addr, "/healthz").unwrap();
    assert_eq!(body, "OK\n");
    server.stop().unwrap();
}

fn http_get(addr: SocketAddr, path: &str) -> Result<String> {
    Ok(ureq::get(&format!("http://{addr}{path}"))
        .call()?
        .body_mut()
        .read_to_string()?)
}

fn agent() -> ureq::Agent {
    ureq::Agent::config_builder()
        .http_status_as_error(false)
        .build()
        .into()
}

fn act(addr: SocketAddr, body: &serde_json::Value, key: Option<&str>) -> (u16, serde_json::Value) {
    let mut req = agent().post(&format!("http://{addr}/act"));
    if let Some(k) = key {
        req = req.header("authorization", &format!("Api-Key {k}"));
    }
    let mut resp = match req.send_json(body) {
        Ok(r) => r,
        // The server answered 413 and closed before the client finished sending the body.
        Err(ureq::Error::Io(e)) if e.kind() == std::io::ErrorKind::BrokenPipe => {
            return (
                413,
                serde_json::json!({"error": "too_large", "message": "closed while sending"}),
            )
        }
        Err(e) => panic!("{e}"),
    };
    let status = resp.status().as_u16();
    let v: serde_json::Value = resp.body_mut().read_json().unwrap();
    (status, v)
}

fn act_body(instruction: &str, side: u32, session: Option<&str>, reset: bool) -> serde_json::Value {
    act_body_v(instruction, &views(side), session, reset)
}

fn noise(side: u32) -> Views {
    let mut x: u32 = 12345;
    let mut f = || {
        RgbImage::from_fn(side, side, |_, _| {
            x = x.wrapping_mul(1_103_515_245).wrapping_add(12345);
            image::Rgb([(x >> 16) as u8, (x >> 8) as u8, (x >> 24) as u8])
        })
    };
    Views {
        left: f(),
        front: f(),
        right: f(),
    }
}

fn act_body_v(
    instruction: &str,
    v: &Views,
    session: Option<&str>,
    reset: bool,
) -> serde_json::Value {
    let mut b = serde_json::json!({
        "instruction": instruction,
        "images": {
            "left": encode_b64_png(&v.left),
            "front": encode_b64_png(&v.front),
            "right": encode_b64_png(&v.right),
        },
        "reset": reset,
    });
    if let Some(s) = session {
        b["session"] = s.into();
    }
    b
}

#[test]
fn sessions_continue_reset_and_unknown_ones_are_refused() {
    let server = start(Limits::default(), None);
    let a = server.addr;
    let (st, r) = act(a, &act_body("go", 8, None, false), None);
    assert_eq!(st, 200, "{r}");
    let id = r["session"].as_str().unwrap().to_string();
    assert_eq!(
        r["actions"],
        serde_json::json!(["move_forward", "turn_left"])
    );
    assert_eq!(r["reasoning"], "step 1");
    let (_, r) = act(a, &act_body("go", 8, Some(&id), false), None);
    assert_eq!(
        (r["session"].as_str(), r["reasoning"].as_str()),
        (Some(id.as_str()), Some("step 2"))
    );
    // reset: a new episode in the same session.
    let (_, r) = act(a, &act_body("go", 8, Some(&id), true), None);
    assert_eq!(r["reasoning"], "step 1");
    // A new instruction starts a new episode too.
    let (_, r) = act(a, &act_body("go", 8, Some(&id), false), None);
    assert_eq!(r["reasoning"], "step 2");
    let (_, r) = act(a, &act_body("elsewhere", 8, Some(&id), false), None);
    assert_eq!(r["reasoning"], "step 1");
    // A client-named session must be started with reset.
    let (st, r) = act(a, &act_body("go", 8, Some("mine"), false), None);
    assert_eq!(
        (st, r["error"].as_str()),
        (404, Some("unknown_session")),
        "{r}"
    );
    assert!(r["message"].as_str().unwrap().contains("reset"), "{r}");
    let (st, _) = act(a, &act_body("go", 8, Some("mine"), true), None);
    assert_eq!(st, 200);
    // No instruction, no images: named.
    let (st, r) = act(a, &serde_json::json!({"session": "x", "reset": true}), None);
    assert_eq!(st, 400);
    assert!(r["message"].as_str().unwrap().contains("images"), "{r}");
    let (st, r) = act(
        a,
        &serde_json::json!({"images": act_body("g", 8, None, false)["images"]}),
        None,
    );
    assert_eq!(st, 400);
    assert!(
        r["message"].as_str().unwrap().contains("instruction"),
        "{r}"
    );
    // Two WebSocket connections have two sessions.
    rt().block_on(async {
        let (mut w1, _) = connect(a, None).await.unwrap();
        let (mut w2, _) = connect(a, None).await.unwrap();
        let v = views(8);
        let r1 = ok(send(&mut w1, &observation("go", &v, None, false, None)).await);
        ok(send(&mut w1, &observation("go", &v, None, false, None)).await);
        let r2 = ok(send(&mut w2, &observation("go", &v, None, false, None)).await);
        assert_ne!(r1.session, r2.session);
        assert_eq!(r2.reasoning.as_deref(), Some("step 1"));
        // A WebSocket may also name a session started over /act.
        let r = ok(send(&mut w2, &observation("go", &v, Some(&id), false, None)).await);
        assert_eq!(r.session, id);
    });
    server.stop().unwrap();
}

#[test]
fn limits_refuse_clearly_and_the_server_keeps_serving() {
    let limits = Limits {
        max_body_bytes: 64 << 10,
        max_image_side: 32,
        max_sessions: 2,
        idle_timeout: Duration::from_millis(700),
        max_in_flight: 1,
    };
    let server = start(limits, Some("sesame"));
    let a = server.addr;
    let key = Some("sesame");
    // Wrong or missing key: 401 on /act and on the upgrade; /healthz needs none.
    let (st, r) = act(a, &act_body("go", 8, None, false), Some("guess"));
    assert_eq!(
        (st, r["error"].as_str()),
        (401, Some("unauthorized")),
        "{r}"
    );
    assert!(r["message"].as_str().unwrap().contains("wrong API key"));
    let (st, r) = act(a, &act_body("go", 8, None, false), None);
    assert_eq!(st, 401);
    assert!(r["message"].as_str().unwrap().contains("Api-Key"), "{r}");
    assert_eq!(http_get(a, "/healthz").unwrap(), "OK\n");
    let e = rt().block_on(connect(a, Some("guess"))).err().unwrap();
    assert!(e.to_string().contains("401"), "{e}");
    // Oversized body (413) and image (400 naming the size).
    let (st, r) = act(a, &act_body_v("go", &noise(200), None, false), key);
    assert_eq!((st, r["error"].as_str()), (413, Some("too_large")), "{r}");
    let (st, r) = act(a, &act_body("go", 33, None, false), key);
    assert_eq!(st, 400);
    assert!(r["message"].as_str().unwrap().contains("33x33"), "{r}");
    rt().block_on(async {
        let (mut ws, _) = connect(a, key).await.unwrap();
        let big = observation("go", &views(100), None, false, None);
        let e = err(send(&mut ws, &big).await);
        assert!(e.starts_with("too_large"), "{e}");
        let e = err(send(&mut ws, &observation("go", &views(33), None, false, None)).await);
        assert!(e.contains("1..=32"), "{e}");
        ok(send(&mut ws, &observation("go", &views(8), None, false, None)).await);
    });
    // Too many sessions: the least recently used is evicted, and says so.
    for s in ["a", "b", "c"] {
        let (st, r) = act(a, &act_body("go", 8, Some(s), true), key);
        assert_eq!(st, 200, "{r}");
    }
    let (st, r) = act(a, &act_body("go", 8, Some("a"), false), key);
    assert_eq!(st, 404, "{r}");
    assert!(r["message"].as_str().unwrap().contains("evicted"), "{r}");
    let (st, _) = act(a, &act_body("go", 8, Some("c"), false), key);
    assert_eq!(st, 200);
    // Idle timeout.
    std::thread::sleep(Duration::from_millis(1500));
    let (st, r) = act(a, &act_body("go", 8, Some("c"), false), key);
    assert_eq!(st, 404, "{r}");
    assert!(r["message"].as_str().unwrap().contains("expired"), "{r}");
    // Back-pressure: one request may wait; the others are refused at once with busy.
    let handles: Vec<_> = (0..4)
        .map(|k| {
            std::thread::spawn(move || {
                act(
                    a,
                    &act_body("slow", 8, Some(&format!("slow{k}")), true),
                    Some("sesame"),
                )
            })
        })
        .collect();
    let results: Vec<(u16, serde_json::Value)> =
        handles.into_iter().map(|h| h.join().unwrap()).collect();
    let busy = results.iter().filter(|(st, _)| *st == 503).count();
    assert!(busy >= 1, "{results:?}");
    for (st, r) in &results {
        assert!(
            *st == 200 || (*st == 503 && r["error"] == "busy"),
            "{st} {r}"
        );
    }
    let (st, _) = act(a, &act_body("go", 8, None, false), key);
    assert_eq!(st, 200);
    server.stop().unwrap();
}

#[test]
fn stopping_closes_websockets_with_going_away() {
    let server = start(Limits::default(), None);
    let addr = server.addr;
    let rt = rt();
    let mut ws = rt.block_on(async { connect(addr, None).await.unwrap().0 });
    let stopper = std::thread::spawn(move || server.stop());
    rt.block_on(async {
        let msg = tokio::time::timeout(Duration::from_secs(10), ws.next())
            .await
            .expect("closed in time");
        match msg {
            Some(Ok(Message::Close(Some(f)))) => assert_eq!(u16::from(f.code), 1001),
            other => panic!("expected a close frame, got {other:?}"),
        }
    });
    stopper.join().unwrap().unwrap();
}
