//! End-to-end checks of `umcot::prepare` on a fresh embedded dataset (issue 5, "What it must
//! show"): the export against an independent re-derivation of every slice, the per-mode record
//! contents, resumption, the `openai` annotator against a local server (interrupted and
//! resumed without re-asking), garbage answers, and bad input.
//!
//! These live in the binary's crate, not in `umcot`'s, because they generate their dataset
//! with the embedded simulator: the method crate does not depend on `housesim`, not even for
//! its tests.

mod prepare_support;

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use prepare_support::{
    completion, dataset, good_answer, rederive, Expected, FakeServer, HashEncoder,
};
use umcot::annotate::openai::{OpenAiAnnotator, OpenAiConfig};
use umcot::annotate::template::TemplateAnnotator;
use umcot::annotate::{AnnotateError, AnnotationInput, Annotator, SECTIONS};
use umcot::export::{export_swift, ImageSource, SwiftRecord};
use umcot::prepare::{run, PrepareOptions};
use umcot::source::Split;
use umcot::vcot::{FutureEncoder, VarScales, VqVaeEncoder};
use umcot::{Mode, SampleStore};

fn opts(data: &Path, out: &Path) -> PrepareOptions {
    let mut o = PrepareOptions::new(data, Split::All, out);
    o.image_size = 32;
    o.var_batch = 8;
    o
}

fn read_export(path: &Path) -> Vec<SwiftRecord> {
    std::fs::read_to_string(path)
        .unwrap()
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            let keys: HashSet<&str> = v.as_object().unwrap().keys().map(|k| k.as_str()).collect();
            let want: HashSet<&str> = [
                "messages",
                "images",
                "future_images",
                "mode",
                "task_dir",
                "end_folder",
                "stop_count",
                "slice_id",
            ]
            .into();
            assert_eq!(keys, want, "exactly the ms-swift fields");
            serde_json::from_value(v).unwrap()
        })
        .collect()
}

fn between<'a>(s: &'a str, a: &str, b: &str) -> &'a str {
    let i = s.find(a).unwrap_or_else(|| panic!("{a} missing in {s}")) + a.len();
    let j = s[i..]
        .find(b)
        .unwrap_or_else(|| panic!("{b} missing in {s}"))
        + i;
    &s[i..j]
}

fn action_names(answer: &str) -> Vec<String> {
    let body = between(answer, "<answer>", "</answer>");
    body.split("|>")
        .filter(|t| !t.is_empty())
        .map(|t| match t.trim_start_matches("<|") {
            "forward" => "move_forward".to_string(),
            "left" => "turn_left".to_string(),
            "right" => "turn_right".to_string(),
            "stop" => "stop".to_string(),
            x => panic!("unexpected token {x}"),
        })
        .collect()
}

/// Checks one record against its re-derived slice and the per-mode rules; `var_tokens` is the
/// number of tokens per `<var>`.
fn check_record(r: &SwiftRecord, e: &Expected, var_tokens: usize, base_history: Option<usize>) {
    let mode = Mode::from_name(&r.mode).unwrap();
    let (prompt, answer) = (&r.messages[0].content, &r.messages[1].content);
    assert_eq!(r.messages[0].role, "user");
    assert_eq!(r.messages[1].role, "assistant");
    assert!(
        prompt.starts_with(mode.gating()),
        "{}: gating pair first",
        r.slice_id
    );
    assert_eq!(
        prompt.matches("<image>").count(),
        r.images.len(),
        "{}: one placeholder per image",
        r.slice_id
    );
    assert!(prompt.contains(&format!("you have output <|stop|> {} times", e.stop_count)));
    let hist = r.images.len() - 3;
    match base_history {
        None => assert_eq!(hist, e.history.len(), "{}: history count", r.slice_id),
        Some(n) => assert!(
            hist < n,
            "{}: an augmented copy has a shorter history",
            r.slice_id
        ),
    }
    assert_eq!(r.stop_count, e.stop_count, "{}: stop count", r.slice_id);
    assert_eq!(action_names(answer), e.actions, "{}: actions", r.slice_id);
    assert_eq!(
        r.future_images.len(),
        e.actions.len(),
        "{}: future images",
        r.slice_id
    );
    assert_eq!(&r.end_folder, e.future.last().unwrap());
    assert_eq!(r.task_dir, e.task_dir);
    for p in r.images.iter().chain(&r.future_images) {
        assert!(Path::new(p).is_absolute() && Path::new(p).is_file(), "{p}");
    }
    let think = between(answer, "<think>", "</think>");
    if mode.textual() {
        let mut at = 0;
        for s in SECTIONS {
            let i = think[at..]
                .find(s)
                .unwrap_or_else(|| panic!("{}: section {s} in {think}", r.slice_id));
            at += i + s.len();
        }
        assert!(!think.contains("<|"), "no action tokens in the reasoning");
    } else {
        assert!(
            think.is_empty(),
            "{}: empty reasoning in {}",
            r.slice_id,
            r.mode
        );
    }
    let vars: Vec<&str> = answer
        .match_indices("<var>")
        .map(|(i, _)| between(&answer[i..], "<var>", "</var>"))
        .collect();
    if mode.visual() {
        assert_eq!(
            vars.len(),
            e.actions.len(),
            "{}: one <var> per future image",
            r.slice_id
        );
        for v in vars {
            assert_eq!(
                v.matches("<|").count(),
                var_tokens,
                "{}: tokens per <var>",
                r.slice_id
            );
            assert!(v.starts_with("<|") && v.ends_with("|>"));
        }
    } else {
        assert_eq!(
            vars,
            vec![""],
            "{}: one empty <var> outside the visual modes",
            r.slice_id
        );
    }
}

/// The official training prompt (`build_user_prompt` of Fantasy-AMAP/fantasy-vln, with the
/// mode's gating pair first), written out literally: an independent statement of the text the
/// prompt builder must produce.
fn official_prompt(mode: Mode, instruction: &str, history: usize, stops: usize) -> String {
    let gating = match mode {
        Mode::NonCot => "<no_textual_think><no_visual_think>",
        Mode::TCot => "<textual_think><no_visual_think>",
        Mode::VCot => "<no_textual_think><visual_think>",
        Mode::MmCot => "<textual_think><visual_think>",
    };
    let mut p = format!(
        "{gating}You are an autonomous navigation robot. You will get a task with historical pictures and current pictures you see.\n\
         Based on this information, you need to decide your next 5 actions, which could involve <|left|>,<|right|>,<|forward|>. \
         If you finish your mission, output <|stop|>. Here are some examples: <|left|><|forward|><|forward|><|stop|>, \
         <|forward|><|forward|><|forward|><|left|><|forward|> or <|stop|>\n"
    );
    if history > 0 {
        p += &format!(
            "# Your historical pictures are: {}\n",
            "<image>".repeat(history)
        );
    }
    p += "# Your current observations are left side: <image>, front side: <image>, right side: <image>\n";
    p += &format!("# Your mission is: {instruction}\n");
    p += &format!(
        "PS: The mission is complex. You may infer several sub-tasks within the mission, and output <|stop|> when a sub-task is achieved. \
         So far, you have output <|stop|> {stops} times. Historical information reflects progress up to the current subgoal. <|NAV|>"
    );
    p
}

/// The upstream-made VQ-VAE (`fixtures/var/vqvae.pth` at the repository root: VAR's 10-scale
/// schedule, 512 codes); panics naming the path when it is missing.
fn fixture_vqvae() -> std::path::PathBuf {
    let p = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/var/vqvae.pth");
    assert!(p.is_file(), "fixture missing: {}", p.display());
    p
}

#[test]
fn export_matches_an_independent_rederivation() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    dataset(&data, 2, 1, 11);
    let expected = rederive(&data);
    assert!(
        expected.len() >= 10,
        "the tiny dataset has slices ({})",
        expected.len()
    );
    let by_key: HashMap<(String, String), &Expected> = expected
        .iter()
        .map(|e| ((e.task_dir.clone(), e.future.last().unwrap().clone()), e))
        .collect();
    assert_eq!(by_key.len(), expected.len());

    let out = d.path().join("samples");
    let enc = HashEncoder::default();
    let ann = TemplateAnnotator::default();
    let rep = run(&opts(&data, &out), Some(&ann), &enc).unwrap();
    assert_eq!(rep.slices, expected.len());
    assert_eq!(rep.annotation_failures, 0);
    assert!(rep.samples > rep.slices, "history perturbation adds copies");

    let store = SampleStore::open(&out).unwrap();
    assert!(store.manifest().complete);
    assert_eq!(store.manifest().var_tokens_per_image, 16);
    // A rerun on the finished store (after a kill that left temporary files in the store and
    // in an image folder) writes nothing new, keeps the manifest's counts and removes the temps.
    let image_dir = std::fs::read_dir(out.join("images"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let temps = [
        out.join(".manifest.json.tmp999-0"),
        image_dir.join(".abc.png.tmp999-1.png"),
    ];
    for t in &temps {
        std::fs::write(t, b"torn").unwrap();
    }
    let again = run(&opts(&data, &out), Some(&ann), &enc).unwrap();
    assert_eq!((again.slices, again.samples), (0, 0));
    assert_eq!(
        SampleStore::open(&out).unwrap().manifest().counts,
        store.manifest().counts
    );
    for t in &temps {
        assert!(!t.exists(), "{} left behind", t.display());
    }
    // The prompt depends only on what the agent has at inference time: the official text
    // filled from the folders on disk (instruction from `config.json`, history and stops from
    // the re-derived slices), not from the sample's own fields.
    for s in store.iter() {
        let e = by_key[&(s.task_dir.clone(), s.end_folder.clone())];
        let config: serde_json::Value = serde_json::from_str(
            &std::fs::read_to_string(data.join(&e.task_dir).join("config.json")).unwrap(),
        )
        .unwrap();
        let instruction = config["Task instruction"].as_str().unwrap();
        // Augmented copies drop history frames (checked against the base in `check_record`).
        let history = if s.aug == 0 {
            e.history.len()
        } else {
            s.history.len()
        };
        for m in Mode::ALL {
            assert_eq!(
                s.prompt(m),
                official_prompt(m, instruction, history, e.stop_count),
                "{} {m}",
                s.slice_id
            );
        }
    }
    let jsonl = d.path().join("out/train.jsonl");
    let st = export_swift(&store, &Mode::ALL, ImageSource::Store, &jsonl).unwrap();
    assert_eq!(st.skipped, [0; 4]);
    let recs = read_export(&jsonl);
    assert_eq!(recs.len(), 4 * store.len());
    let base_hist: HashMap<String, usize> = store
        .iter()
        .filter(|s| s.aug == 0)
        .map(|s| (s.slice_id.clone(), s.history.len()))
        .collect();
    let mut seen: HashSet<(String, String)> = HashSet::new();
    let mut copies = 0;
    for r in &recs {
        let e = by_key[&(r.task_dir.clone(), r.end_folder.clone())];
        let base = r.slice_id.rsplit_once("-a").map(|(b, _)| b.to_string());
        match base.filter(|b| base_hist.contains_key(b)) {
            Some(b) => {
                check_record(r, e, 16, Some(base_hist[&b]));
                copies += 1;
            }
            None => {
                check_record(r, e, 16, None);
                seen.insert((r.slice_id.clone(), r.mode.clone()));
            }
        }
    }
    assert_eq!(seen.len(), 4 * expected.len(), "every slice in every mode");
    assert!(copies > 0);
    // Dataset image paths point at the source views.
    let jd = d.path().join("dataset.jsonl");
    export_swift(&store, &[Mode::NonCot], ImageSource::Dataset, &jd).unwrap();
    let r0 = &read_export(&jd)[0];
    assert!(r0.images[0].starts_with(data.canonicalize().unwrap().to_str().unwrap()));
    assert!(r0.images.last().unwrap().ends_with("right.png"));

    // A second run over the finished store writes nothing and encodes nothing.
    let rep2 = run(&opts(&data, &out), Some(&ann), &enc).unwrap();
    assert_eq!((rep2.slices, rep2.samples, rep2.var_encoded), (0, 0, 0));
    assert_eq!(SampleStore::open(&out).unwrap().len(), store.len());
    // Different settings on the same store are refused, naming the field.
    let mut o = opts(&data, &out);
    o.scales = VarScales::parse("1-4").unwrap();
    let e = run(&o, Some(&ann), &enc).unwrap_err();
    assert!(format!("{e:#}").contains("var_scales"), "{e:#}");
}

#[test]
fn no_augment_and_scales_one_to_four() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    dataset(&data, 1, 1, 5);
    let expected = rederive(&data);
    let out = d.path().join("samples");
    let mut o = opts(&data, &out);
    o.history_augment = false;
    o.scales = VarScales::parse("1-4").unwrap();
    let enc = HashEncoder::default();
    let rep = run(&o, None, &enc).unwrap();
    assert_eq!((rep.slices, rep.samples), (expected.len(), expected.len()));
    let store = SampleStore::open(&out).unwrap();
    // every future front view encoded once (cache by content hash)
    let distinct: HashSet<&str> = store
        .iter()
        .flat_map(|s| s.future.iter().map(|f| f.hash.as_str()))
        .collect();
    assert_eq!(enc.calls.load(Ordering::SeqCst), distinct.len());
    let jsonl = d.path().join("x.jsonl");
    let st = export_swift(&store, &Mode::ALL, ImageSource::Store, &jsonl).unwrap();
    // no annotator: the textual modes are skipped, the others complete
    assert_eq!(st.per_mode, [expected.len(), 0, expected.len(), 0]);
    assert_eq!(st.skipped, [0, expected.len(), 0, expected.len()]);
    for r in read_export(&jsonl) {
        let e = expected
            .iter()
            .find(|e| e.task_dir == r.task_dir && e.future.last() == Some(&r.end_folder))
            .unwrap();
        check_record(&r, e, 30, None);
    }
    // stored images are resized once to the training resolution
    let s0 = &store.samples()[0];
    let img = store.load_image(&s0.current[1]).unwrap();
    assert_eq!(img.dimensions(), (32, 32));

    // The shifted-window switch adds only complex or stop-holding chunks, never duplicates.
    let out2 = d.path().join("shifted");
    let mut o2 = opts(&data, &out2);
    o2.history_augment = false;
    o2.shifted_windows = true;
    let rep2 = run(&o2, None, &enc).unwrap();
    assert!(
        rep2.slices > expected.len(),
        "{} shifted slices",
        rep2.slices - expected.len()
    );
    let shifted = SampleStore::open(&out2).unwrap();
    let mut keys = HashSet::new();
    for s in shifted.iter() {
        assert!(
            keys.insert((s.current_folder.clone(), s.end_folder.clone())),
            "duplicate"
        );
        if s.offset > 0 {
            let complex = umcot::augment::action_complexity(&s.actions, 5) > 0.7;
            assert!(complex || s.actions.contains(&lhvln::Action::Stop));
            assert!(s.actions.len() <= 5 && s.future.len() == s.actions.len());
        }
    }
}

/// Wraps an annotator and panics after `limit` answers (a run killed mid-annotation).
struct Crashing<'a> {
    inner: &'a dyn Annotator,
    done: AtomicUsize,
    limit: usize,
}

impl Annotator for Crashing<'_> {
    fn id(&self) -> String {
        self.inner.id()
    }
    fn annotate(&self, input: &AnnotationInput) -> Result<String, AnnotateError> {
        if self.done.fetch_add(1, Ordering::SeqCst) >= self.limit {
            panic!("simulated kill");
        }
        self.inner.annotate(input)
    }
}

fn openai(url: &str) -> OpenAiAnnotator {
    let mut cfg = OpenAiConfig::new(url, "test-vl");
    cfg.backoff = std::time::Duration::from_millis(5);
    cfg.max_backoff = std::time::Duration::from_millis(20);
    cfg.max_attempts = 3;
    cfg.timeout = std::time::Duration::from_secs(10);
    OpenAiAnnotator::new(cfg)
}

#[test]
fn openai_resumes_without_asking_twice() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    dataset(&data, 1, 2, 3);
    let expected = rederive(&data);
    // 429 on the first try of every request, then a good answer.
    let server = FakeServer::start(|body, nth| {
        if nth == 1 {
            (429, "{\"error\": \"slow down\"}".into())
        } else {
            (200, completion(&good_answer(body)))
        }
    });
    let ann = openai(&server.url);
    let out = d.path().join("samples");
    let mut o = opts(&data, &out);
    o.concurrency = 2;
    o.history_augment = false;
    let enc = HashEncoder::default();
    let crashing = Crashing {
        inner: &ann,
        done: AtomicUsize::new(0),
        limit: 4,
    };
    let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        run(&o, Some(&crashing), &enc)
    }));
    assert!(r.is_err(), "the first run is killed");
    let first: HashSet<String> = server.received().into_iter().collect();
    assert!(
        first.len() >= 4,
        "answers received before the kill: {}",
        first.len()
    );
    let requests_before = server.received().len();

    let rep = run(&o, Some(&ann), &enc).unwrap();
    assert!(
        rep.annotations_cached >= 4,
        "finished slices come from the cache ({rep:?})"
    );
    assert_eq!(rep.annotation_failures, 0);
    assert_eq!(rep.slices, expected.len());
    let after = &server.received()[requests_before..];
    for h in after {
        assert!(
            !first.contains(h),
            "a slice answered before the kill was asked again"
        );
    }
    let store = SampleStore::open(&out).unwrap();
    assert_eq!(store.len(), expected.len());
    assert!(store.iter().all(|s| s.tcot.is_some()));
    // one request body: <= 20 history + 3 current images as data URLs, the GT actions.
    let s = &store.samples()[0];
    let text = s.tcot.as_deref().unwrap();
    assert!(
        text.contains(&format!("shown {} pictures", s.history.len().min(20) + 3)),
        "{text}"
    );
}

#[test]
fn garbage_answers_are_recorded_as_failures_and_nothing_is_lost() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    dataset(&data, 1, 1, 9);
    let expected = rederive(&data);
    let calls = Arc::new(AtomicUsize::new(0));
    let c2 = calls.clone();
    let server = FakeServer::start(move |_, _| {
        let k = c2.fetch_add(1, Ordering::SeqCst);
        match k % 4 {
            0 => (200, "this is not json".into()),
            1 => (
                200,
                completion("Sure! Here is my reasoning without any structure."),
            ),
            2 => (503, "overloaded".into()),
            _ => (200, "{\"choices\": []}".into()),
        }
    });
    let ann = openai(&server.url);
    let out = d.path().join("samples");
    let mut o = opts(&data, &out);
    o.history_augment = false;
    let rep = run(&o, Some(&ann), &HashEncoder::default()).unwrap();
    assert_eq!(rep.slices, expected.len());
    assert_eq!(rep.annotation_failures, expected.len());
    assert_eq!(
        calls.load(Ordering::SeqCst),
        3 * expected.len(),
        "3 attempts per slice"
    );
    let store = SampleStore::open(&out).unwrap();
    assert_eq!(
        store.len(),
        expected.len(),
        "samples are kept for the non-textual modes"
    );
    assert!(store
        .iter()
        .all(|s| s.tcot.is_none() && s.tcot_error.is_some()));
    assert_eq!(store.manifest().counts.tcot_failed, expected.len());
    let jsonl = d.path().join("x.jsonl");
    let st = export_swift(&store, &Mode::ALL, ImageSource::Store, &jsonl).unwrap();
    assert_eq!(st.per_mode, [expected.len(), 0, expected.len(), 0]);
    // A rerun does not pay again for recorded failures unless asked.
    let before = calls.load(Ordering::SeqCst);
    run(&o, Some(&ann), &HashEncoder::default()).unwrap();
    assert_eq!(calls.load(Ordering::SeqCst), before);
    // Once the endpoint is fixed, --retry-failed re-annotates them in place.
    let fixed = FakeServer::start(|body, _| (200, completion(&good_answer(body))));
    o.retry_failed = true;
    let rep = run(&o, Some(&openai(&fixed.url)), &HashEncoder::default()).unwrap();
    assert_eq!(
        (rep.slices, rep.samples, rep.annotated),
        (0, 0, expected.len())
    );
    let store = SampleStore::open(&out).unwrap();
    assert_eq!(store.len(), expected.len());
    assert!(store.iter().all(|s| s.tcot.is_some()));
    assert_eq!(
        (
            store.manifest().counts.tcot,
            store.manifest().counts.tcot_failed
        ),
        (expected.len(), 0)
    );
    let st = export_swift(&store, &Mode::ALL, ImageSource::Store, &jsonl).unwrap();
    assert_eq!(st.per_mode, [expected.len(); 4]);
}

#[test]
fn bad_input_is_a_clear_error_or_a_recorded_failure() {
    let d = tempfile::tempdir().unwrap();
    let data = d.path().join("data");
    dataset(&data, 1, 3, 21);
    let tasks: Vec<Expected> = rederive(&data);
    let mut dirs: Vec<String> = tasks.iter().map(|e| e.task_dir.clone()).collect();
    dirs.dedup();
    assert_eq!(dirs.len(), 3);
    // task 2: a missing image; task 3: a step folder gone (image count != actions).
    let t2 = data.join(&dirs[1]).join("success/trial_1");
    let victim = tasks.iter().find(|e| e.task_dir == dirs[1]).unwrap().future[2].clone();
    std::fs::remove_file(t2.join(&victim).join("front.png")).unwrap();
    let t3 = data.join(&dirs[2]).join("success/trial_1");
    let gone = tasks.iter().find(|e| e.task_dir == dirs[2]).unwrap().future[1].clone();
    std::fs::remove_dir_all(t3.join(&gone)).unwrap();

    let out = d.path().join("samples");
    let mut o = opts(&data, &out);
    o.history_augment = false;
    let enc = HashEncoder::default();
    let e = run(&o, None, &enc).unwrap_err();
    let msg = format!("{e:#}");
    assert!(
        msg.contains("missing image") && msg.contains(&victim),
        "{msg}"
    );
    assert!(msg.contains("--skip-bad"), "{msg}");
    // the first task's samples survived the failed run
    let n1 = tasks.iter().filter(|e| e.task_dir == dirs[0]).count();
    assert_eq!(SampleStore::open(&out).unwrap().len(), n1);

    o.skip_bad = true;
    let rep = run(&o, None, &enc).unwrap();
    assert_eq!(rep.bad_trajectories, 2);
    assert_eq!(rep.slices, 0, "the first task is not prepared twice");
    let store = SampleStore::open(&out).unwrap();
    assert_eq!(store.len(), n1);
    assert_eq!(store.manifest().counts.bad_trajectories, 2);
    let failures = std::fs::read_to_string(out.join("failures.jsonl")).unwrap();
    assert!(failures.contains("missing image"), "{failures}");
    assert!(
        failures.contains("step folders but task.json has"),
        "{failures}"
    );
    // no temporary files left behind by the atomic writes (`.lock` is the store's lock file)
    let tmp: Vec<_> = walk(&out)
        .into_iter()
        .filter(|p| {
            let name = Path::new(p).file_name().unwrap().to_str().unwrap();
            name.starts_with('.') && name != ".lock"
        })
        .collect();
    assert!(tmp.is_empty(), "{tmp:?}");
}

fn walk(p: &Path) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(p).unwrap() {
        let e = e.unwrap().path();
        if e.is_dir() {
            out.extend(walk(&e));
        } else {
            out.push(e.display().to_string());
        }
    }
    out
}

#[test]
fn hash_encoder_is_a_valid_future_encoder() {
    // guards the stand-in used above: the real per-scale sizes
    let img = image::RgbImage::new(8, 8);
    let t = HashEncoder::default().encode(&[img], 4).unwrap();
    assert_eq!(
        t[0].iter().map(|s| s.len()).collect::<Vec<_>>(),
        vec![1, 4, 9, 16]
    );
}

#[test]
fn vqvae_encoder_tokens_futures_at_scale_four() {
    // The real tokenizer (the random-weight fixture) behind the cache: 16 tokens per image at
    // scale 4, 30 for scales 1-4, ids inside the fixture's 512-entry codebook, deterministic.
    let enc = VqVaeEncoder::load(&fixture_vqvae(), &candle_core::Device::Cpu).unwrap();
    assert_eq!(enc.image_size(), 256);
    assert!(enc.describe().contains("vqvae.pth"));
    let imgs: Vec<image::RgbImage> = (0..3u8)
        .map(|k| {
            image::RgbImage::from_fn(64, 64, |x, y| {
                image::Rgb([x as u8 * 4, y as u8 * 4, k * 80])
            })
        })
        .collect();
    let t0 = std::time::Instant::now();
    let per = enc.encode(&imgs, 4).unwrap();
    eprintln!(
        "VQ-VAE fixture: {:.3} s per image",
        t0.elapsed().as_secs_f64() / 3.0
    );
    assert_eq!(per.len(), 3);
    for p in &per {
        assert_eq!(
            p.iter().map(|s| s.len()).collect::<Vec<_>>(),
            vec![1, 4, 9, 16]
        );
        assert!(p.iter().flatten().all(|&t| t < 512));
    }
    let d = tempfile::tempdir().unwrap();
    let mut cache = umcot::vcot::VarCache::open(&d.path().join("c.jsonl")).unwrap();
    let s4 = VarScales::parse("4").unwrap();
    let items: Vec<(String, &image::RgbImage)> = imgs
        .iter()
        .enumerate()
        .map(|(i, m)| (format!("h{i}"), m))
        .collect();
    assert_eq!(cache.encode_missing(&enc, &s4, &items, 2).unwrap(), 3);
    assert_eq!(cache.get("h1").unwrap(), &per[1][3]);
    assert_eq!(
        cache.encode_missing(&enc, &s4, &items, 2).unwrap(),
        0,
        "cached by hash"
    );
    let again = umcot::vcot::VarCache::open(&d.path().join("c.jsonl")).unwrap();
    assert_eq!(again.len(), 3, "the cache persists");
    // A shorter schedule: 64 px inputs, same per-scale sizes, scales beyond it refused.
    let fast = VqVaeEncoder::load_with_schedule(
        &fixture_vqvae(),
        &candle_core::Device::Cpu,
        &[1, 2, 3, 4],
    )
    .unwrap();
    assert_eq!(fast.image_size(), 64);
    assert!(fast.describe().contains("schedule [1, 2, 3, 4]"));
    let t = fast.encode(&imgs[..1], 4).unwrap();
    assert_eq!(
        t[0].iter().map(|s| s.len()).collect::<Vec<_>>(),
        vec![1, 4, 9, 16]
    );
    assert!(fast.encode(&imgs[..1], 5).is_err());
    assert!(VqVaeEncoder::load_with_schedule(
        &fixture_vqvae(),
        &candle_core::Device::Cpu,
        &[1, 2, 4]
    )
    .is_err());
}
