//! The export against an independent re-derivation of every slice: the per-mode record
//! contents, the official prompt text, resumption on a finished store, and the variants without
//! augmentation, with scales 1-4 and with shifted windows.

use std::collections::{HashMap, HashSet};
use std::path::Path;
use std::sync::atomic::Ordering;

use umcot::annotate::template::TemplateAnnotator;
use umcot::annotate::SECTIONS;
use umcot::export::{export_swift, ImageSource, SwiftRecord};
use umcot::prepare::run;
use umcot::vcot::VarScales;
use umcot::{Mode, SampleStore};

use crate::opts;
use crate::prepare_support::{dataset, rederive, Expected, HashEncoder};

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
