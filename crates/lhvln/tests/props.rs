//! Property tests of the parsers and validators at the crate's boundaries: LH-VLN task JSON,
//! folder names, subtask strings, results records and files. Every input gives `Ok` or a clean
//! `Err`, never a panic; a record that validates yields metrics in their ranges.

use lhvln::format::{
    parse_move_to, parse_region_label, StepFolder, StepTask, TaskConfig, TaskRecord,
};
use lhvln::metrics::compute_buckets;
use lhvln::{EpisodeKind, EpisodeRecord, IsrMode, Robot};
use proptest::prelude::*;

/// A valid task.json to mutate.
const TASK: &str = r#"{"Task instruction": "Go", "Subtask list": ["Move_to('bed_1')"],
 "Robot": "spot", "Scene": "00800-x", "Object": ["bed"], "Region": ["1"], "Region Name": ["Bedroom"],
 "trial": {"trial_0": {"pos": [[0.0, 0.1, 0.0], [0.0, 0.1, -0.25]], "yaw": [180, 180],
 "action": ["stop", "move_forward"]}}}"#;

/// `TASK` with one byte range replaced by `patch`: near-valid JSON that reaches deep fields.
fn mutated(at: usize, len: usize, patch: &str) -> String {
    let at = at % TASK.len();
    let end = (at + len).min(TASK.len());
    let (mut a, mut b) = (at, end);
    while !TASK.is_char_boundary(a) {
        a -= 1;
    }
    while !TASK.is_char_boundary(b) {
        b += 1;
    }
    format!("{}{patch}{}", &TASK[..a], &TASK[b..])
}

fn record() -> impl Strategy<Value = EpisodeRecord> {
    let n = 0usize..5;
    n.prop_flat_map(|n| {
        let m = 0usize..=n + 1;
        (
            proptest::collection::vec(any::<bool>(), n),
            proptest::collection::vec(any::<bool>(), n..=n + 1),
            proptest::collection::vec(-3i64..2_000_000_000_000, m.clone()),
            proptest::collection::vec(
                prop_oneof![-1.0f64..50.0, Just(f64::INFINITY), Just(0.0)],
                m.clone(),
            ),
            proptest::collection::vec(prop_oneof![-2i64..100, Just(i64::MAX / 2)], n..=n + 1),
            proptest::collection::vec(prop_oneof![-1.0f64..50.0, Just(f64::INFINITY)], m),
            any::<bool>(),
        )
    })
    .prop_map(|(s, o, ns, ne, gs, gp, step)| EpisodeRecord {
        episode: "e".into(),
        kind: if step {
            EpisodeKind::Step
        } else {
            EpisodeKind::Lh
        },
        robot: Robot::Spot,
        successes: s,
        oracle_successes: o,
        navigation_steps: ns,
        navigation_errors: ne,
        gt_step: gs,
        gt_path: gp,
        extra: Default::default(),
    })
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(128))]

    #[test]
    fn folder_names_and_subtasks_parse_or_err(s in "\\PC{0,40}") {
        let _ = StepFolder::parse(&s);
        let _ = parse_move_to(&s);
        let _ = parse_region_label(&s);
        let _ = lhvln::format::scene_number(&s);
    }

    #[test]
    fn valid_folder_names_round_trip(step in -1i64..100_000, a in 0usize..4, target in "[a-z _]{1,12}") {
        let action = [lhvln::Action::Stop, lhvln::Action::MoveForward, lhvln::Action::TurnLeft, lhvln::Action::TurnRight][a];
        let f = StepFolder { step, action, target };
        prop_assert_eq!(StepFolder::parse(&f.name()).unwrap(), f);
    }

    #[test]
    fn task_json_parses_or_errs(at in 0usize..400, len in 0usize..12, patch in "[\\[\\]{}\",:0-9a-z_ -]{0,8}") {
        let text = mutated(at, len, &patch);
        if let Ok(r) = serde_json::from_str::<TaskRecord>(&text) {
            if r.validate().is_ok() {
                let _ = (r.gt_step(), r.expert_actions(), r.start_pose(), r.num_states());
                let _ = lhvln::format::writer::step_folders_for(&r);
            }
        }
        let _ = serde_json::from_str::<TaskConfig>(&text).map(|c| c.targets());
        let _ = serde_json::from_str::<StepTask>(&text).map(|t| t.validate());
    }

    #[test]
    fn records_validate_or_err_and_valid_ones_score_in_range(r in record()) {
        if r.validate().is_ok() {
            let b = compute_buckets(std::slice::from_ref(&r), IsrMode::Micro);
            for m in b.values() {
                for x in [m.sr, m.osr, m.isr, m.csr] {
                    prop_assert!((0.0..=1.0).contains(&x), "{:?}", m);
                }
                prop_assert!(m.spl.is_nan() || (0.0..=1.0).contains(&m.spl), "{:?}", m);
                prop_assert!(m.cgt.is_nan() || (0.0..=1.0 + 1e-9).contains(&m.cgt), "{:?}", m);
            }
        }
    }

    #[test]
    fn results_files_read_or_err(bytes in proptest::collection::vec(any::<u8>(), 0..300)) {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("r.jsonl");
        std::fs::write(&p, &bytes).unwrap();
        let _ = lhvln::results::read_results(&p);
    }
}

#[test]
fn impossible_records_are_refused_with_the_field() {
    let ok: EpisodeRecord = serde_json::from_str(
        r#"{"episode": "e", "kind": "lh", "robot": "spot", "successes": [true, false],
            "oracle_successes": [true, true], "navigation_steps": [3, 4],
            "navigation_errors": [0.5, 3.0], "gt_step": [3, 3], "gt_path": [2.0, 4.0]}"#,
    )
    .unwrap();
    ok.validate().unwrap();
    type Mutation = Box<dyn Fn(&mut EpisodeRecord)>;
    let cases: Vec<(&str, Mutation)> = vec![
        (
            "no subtasks",
            Box::new(|r| {
                r.successes.clear();
                r.oracle_successes.clear();
                r.gt_step.clear();
                r.navigation_steps.clear();
                r.navigation_errors.clear();
                r.gt_path.clear();
            }),
        ),
        (
            "navigation_steps[1] = -4",
            Box::new(|r| r.navigation_steps[1] = -4),
        ),
        ("gt_step[0] = -1", Box::new(|r| r.gt_step[0] = -1)),
        (
            "gt_step[0] = 9223372036854775807",
            Box::new(|r| r.gt_step[0] = i64::MAX),
        ),
        (
            "navigation_errors[0] = -0.5",
            Box::new(|r| r.navigation_errors[0] = -0.5),
        ),
        ("gt_path[1] = NaN", Box::new(|r| r.gt_path[1] = f64::NAN)),
        ("different lengths", Box::new(|r| r.gt_step.push(1))),
        ("gt_path has 3 entries", Box::new(|r| r.gt_path.push(1.0))),
    ];
    for (want, mutate) in cases {
        let mut r = ok.clone();
        mutate(&mut r);
        let e = format!("{:#}", r.validate().unwrap_err());
        assert!(e.contains(want), "{want}: {e}");
    }
}
