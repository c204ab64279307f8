//! Bad input: a missing image or step folder is a clear error naming it, or with `--skip-bad`
//! a recorded failure, and the atomic writes leave no temporary files.

use std::path::Path;

use umcot::prepare::run;
use umcot::SampleStore;

use crate::opts;
use crate::prepare_support::{dataset, rederive, Expected, HashEncoder};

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
