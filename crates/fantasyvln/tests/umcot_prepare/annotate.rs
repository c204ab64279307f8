//! The `openai` annotator against a local server: a run killed mid-annotation resumes without
//! asking twice, and garbage answers are recorded as failures (retried on request) without
//! losing samples.

use std::collections::HashSet;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use umcot::annotate::openai::{OpenAiAnnotator, OpenAiConfig};
use umcot::annotate::{AnnotateError, AnnotationInput, Annotator};
use umcot::export::{export_swift, ImageSource};
use umcot::prepare::run;
use umcot::{Mode, SampleStore};

use crate::opts;
use crate::prepare_support::{completion, dataset, good_answer, rederive, FakeServer, HashEncoder};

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
