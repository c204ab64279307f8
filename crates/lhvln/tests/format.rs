//! The reader on a hand-written miniature of the real LH-VLN layout, writer round trips, and
//! bad input (missing image, truncated JSON, unknown action name).

use std::path::Path;

use lhvln::format::*;
use lhvln::{Action, EpisodeKind, Robot, Views};

const INSTR: &str = "Get the vacuum cleaner in garage and place it on the kitchen_table in kitchen";

fn config_json() -> String {
    format!(
        r#"{{
  "Task instruction": "{INSTR}",
  "Subtask list": ["Move_to('vacuum cleaner_1')", "Grab('vacuum cleaner')", "Move_to('kitchen_table_2')", "Release('vacuum cleaner')"],
  "Robot": "stretch",
  "Scene": "00800-TEEsavR23oF",
  "Object": [["vacuum cleaner", "Region 1: Garage"], ["kitchen_table", "Region 2: Kitchen"]]
}}"#
    )
}

// trial_0: dummy stop, 3 moves, terminal stop; trial_1: 2 moves, terminal stop.
fn task_json(action_1_0: &str) -> String {
    format!(
        r#"{{
  "Task instruction": "{INSTR}",
  "Subtask list": ["Move_to('vacuum cleaner_1')", "Grab('vacuum cleaner')", "Move_to('kitchen_table_2')", "Release('vacuum cleaner')"],
  "Robot": "stretch", "Scene": "00800-TEEsavR23oF",
  "Object": ["vacuum cleaner", "kitchen_table"], "Region": ["1", "2"], "Region Name": ["Garage", "Kitchen"],
  "Batch": "/batch_7", "Room": ["Garage", "Kitchen"],
  "Geo dis": [0.8, 0.6],
  "trial": {{
    "trial_1": {{"pos": [[0.5, 0.1, -1.25], [0.5, 0.1, -1.5], [0.5, 0.1, -1.5]], "yaw": [180, 180, 180],
                 "action": ["{action_1_0}", "move_forward", "stop"]}},
    "trial_0": {{"pos": [[0.0, 0.1, 0.0], [0.0, 0.1, -0.25], [0.0, 0.1, -0.25], [0.25, 0.1, -0.5], [0.25, 0.1, -0.5]],
                 "yaw": [180, 180.0, -150, -150, -150],
                 "action": ["stop", "move_forward", "turn_left", "move_forward", "stop"]}}
  }}
}}"#
    )
}

const FOLDERS: [&str; 8] = [
    "-1_stop_for_vacuum cleaner",
    "0_move_forward_for_vacuum cleaner",
    "1_turn_left_for_vacuum cleaner",
    "2_move_forward_for_vacuum cleaner",
    "2_stop_for_vacuum cleaner",
    "3_move_forward_for_kitchen_table",
    "4_move_forward_for_kitchen_table",
    "4_stop_for_kitchen_table",
];

fn png(path: &Path, shade: u8) {
    let img = image::RgbaImage::from_pixel(4, 4, image::Rgba([shade, 10, 20, 255]));
    img.save(path).unwrap();
}

/// Writes the miniature dataset by hand (no use of the crate's writer).
fn miniature(root: &Path, action_1_0: &str) {
    let tdir = task_dir(root).join(INSTR);
    let trial = tdir.join("success/trial_1");
    std::fs::create_dir_all(&trial).unwrap();
    std::fs::write(tdir.join("config.json"), config_json()).unwrap();
    std::fs::write(trial.join("task.json"), task_json(action_1_0)).unwrap();
    std::fs::write(trial.join("fantasyvln_meta.json"), "{\"anything\": 1}").unwrap();
    std::fs::write(trial.join("Go to the table.json"), "{}").unwrap();
    for (i, f) in FOLDERS.iter().enumerate() {
        let d = trial.join(f);
        std::fs::create_dir_all(&d).unwrap();
        for v in ["left.png", "front.png", "right.png"] {
            png(&d.join(v), i as u8 * 10);
        }
    }
    let st = root.join("step_task/batch_7");
    std::fs::create_dir_all(&st).unwrap();
    std::fs::write(
        st.join("Move forward and then go to the kitchen_table.json"),
        format!(
            r#"{{"trajectory path": "task/batch_7/2/{INSTR}/success/trial_1", "start": 3, "end": 4,
               "Robot": "stretch", "Scene": "00800-TEEsavR23oF", "target": ["kitchen_table"], "Region": ["2"],
               "start_pos": [0.25, 0.1, -0.5], "start_yaw": -150,
               "Task instruction": "Move forward and then go to the kitchen_table."}}"#
        ),
    )
    .unwrap();
    // A second task in a train scene (no trial) with its gt_step in episode_task.
    let tdir2 = root.join("task/batch_1/2/Take the bag in bedroom to the desk in office");
    std::fs::create_dir_all(&tdir2).unwrap();
    std::fs::write(
        tdir2.join("config.json"),
        r#"{"Task instruction": "Take the bag in bedroom to the desk in office",
            "Subtask list": ["Move_to('bag_0')", "Grab('bag')", "Move_to('desk_4')", "Release('bag')"],
            "Robot": "spot", "Scene": "00012-abcdefghijk",
            "Object": [["bag", "Region 0: Bedroom"], ["desk", "Region 4: Office"]]}"#,
    )
    .unwrap();
    let ep = r#"{"episode_1": {"lh_task": {"Task instruction": "Take the bag in bedroom to the desk in office",
            "Subtask list": ["Move_to('bag_0')", "Grab('bag')", "Move_to('desk_4')", "Release('bag')"],
            "Robot": "spot", "Scene": "00012-abcdefghijk",
            "Object": [["bag", "Region 0: Bedroom"], ["desk", "Region 4: Office"]], "gt_step": [40, 31]},
            "st_task": []}}"#;
    std::fs::create_dir_all(root.join("episode_task")).unwrap();
    let f = std::fs::File::create(root.join("episode_task/batch_1.json.gz")).unwrap();
    let mut gz = flate2::write::GzEncoder::new(f, flate2::Compression::default());
    std::io::Write::write_all(&mut gz, ep.as_bytes()).unwrap();
    gz.finish().unwrap();
}

#[test]
fn reads_the_miniature_real_layout() {
    let tmp = miniature_in_tempdir("move_forward");
    let ds = Dataset::open(tmp.path()).unwrap();

    let test = ds.lh_tasks(Split::Test).unwrap();
    assert_eq!(test.len(), 1);
    let t = &test[0];
    assert_eq!((t.batch.as_str(), t.num_subtasks), ("batch_7", 2));
    let targets = t.config.targets().unwrap();
    assert_eq!(targets[0].category, "vacuum cleaner");
    assert_eq!(targets[1].category, "kitchen_table");
    assert_eq!(targets[1].region, "2");
    assert_eq!(targets[1].region_name, "Kitchen");
    let rec = t.record.as_ref().unwrap();
    assert_eq!(rec.trials.len(), 2);
    assert_eq!(rec.trials[0].yaw, vec![180, 180, -150, -150, -150]);
    assert_eq!(rec.gt_step(), vec![4, 2]);
    assert_eq!(rec.extra["Batch"], "/batch_7");

    let traj = ds.trajectory(t).unwrap();
    let names: Vec<String> = traj.iter().map(|s| s.folder.name()).collect();
    assert_eq!(names, FOLDERS);
    assert_eq!(traj[5].stage, 1);
    assert_eq!(traj[5].pose.position, [0.5, 0.1, -1.25]);
    let views = io::read_views(&traj[3].dir).unwrap();
    assert_eq!(views.front.get_pixel(0, 0).0, [30, 10, 20]);
    // The generator's folder rule reproduces the on-disk names.
    let gen: Vec<String> = step_folders_for(rec).iter().map(|f| f.name()).collect();
    assert_eq!(gen, FOLDERS);

    let eps = ds.episodes(Split::All, true).unwrap();
    assert_eq!(eps.len(), 3);
    let train = eps.iter().find(|e| e.scene.starts_with("00012")).unwrap();
    assert_eq!(train.gt_step, vec![40, 31]);
    assert_eq!(train.robot, Robot::Spot);
    assert!(train.start.is_none());
    let lh = eps
        .iter()
        .find(|e| e.scene.starts_with("00800") && e.kind == EpisodeKind::Lh)
        .unwrap();
    assert_eq!(lh.id, format!("batch_7/2/{INSTR}"));
    assert_eq!(lh.gt_step, vec![4, 2]);
    assert_eq!(lh.start.unwrap().yaw_deg, 180);
    use Action::*;
    assert_eq!(
        lh.expert_actions.as_deref().unwrap(),
        [
            MoveForward,
            TurnLeft,
            MoveForward,
            Stop,
            MoveForward,
            MoveForward,
            Stop
        ]
    );
    let st = eps.iter().find(|e| e.kind == EpisodeKind::Step).unwrap();
    assert_eq!(st.gt_step, vec![2]);
    assert_eq!(st.targets[0].region_name, "Kitchen");
    assert_eq!(st.start.unwrap().yaw_deg, -150);
    assert_eq!(
        st.expert_actions.as_deref().unwrap(),
        [MoveForward, MoveForward, Stop]
    );
    assert_eq!(
        st.id,
        "step/batch_7/Move forward and then go to the kitchen_table"
    );

    let train_only = ds.episodes(Split::Train, true).unwrap();
    assert_eq!(train_only.len(), 1);
    assert!(ds.episodes(Split::Val, true).unwrap().is_empty());
    let segs = segments(rec);
    assert_eq!(segs.len(), 2);
    assert_eq!(
        (segs[0].start, segs[0].end, segs[1].start, segs[1].end),
        (0, 2, 3, 4)
    );
    assert_eq!(segs[1].start_pose.position, [0.25, 0.1, -0.5]);
}

#[test]
fn writer_round_trips_and_is_deterministic() {
    let src = tempfile::tempdir().unwrap();
    miniature(src.path(), "move_forward");
    let ds = Dataset::open(src.path()).unwrap();
    let t = ds.lh_tasks(Split::Test).unwrap().remove(0);
    let rec = t.record.clone().unwrap();

    let write = |root: &Path| {
        let dir = write_config(root, "batch_7", &t.config).unwrap();
        write_task_record(&dir, &rec).unwrap();
        let img = image::RgbImage::from_pixel(3, 3, image::Rgb([1, 2, 3]));
        let views = Views {
            left: img.clone(),
            front: img.clone(),
            right: img,
        };
        for f in step_folders_for(&rec) {
            write_step(&dir, &f, &views).unwrap();
        }
        let meta = TaskMeta {
            schema: META_SCHEMA.into(),
            scene: t.config.scene.clone(),
            robot: Robot::Stretch,
            size: 3,
            rooms: vec![],
            objects: vec![],
            steps: vec![],
        };
        write_meta(&dir, &meta).unwrap();
        let st = StepTask {
            trajectory_path: format!("{}/success/trial_1", t.rel_dir),
            start: 3,
            end: 4,
            robot: Robot::Stretch,
            scene: t.config.scene.clone(),
            target: vec!["kitchen_table".into()],
            region: vec!["2".into()],
            start_pos: [0.25, 0.1, -0.5],
            start_yaw: -150,
            task_instruction: "Go to the table.".into(),
            extra: Default::default(),
        };
        write_step_task(root, "batch_7", &st).unwrap();
        let ef = EpisodeFile {
            entries: vec![(
                "episode_0".into(),
                EpisodeEntry {
                    lh_task: LhTask::new(t.config.clone(), &rec.gt_step()),
                    st_task: vec![st],
                },
            )],
        };
        write_episode_file(root, "batch_7", &ef).unwrap();
    };
    let a = tempfile::tempdir().unwrap();
    let b = tempfile::tempdir().unwrap();
    write(a.path());
    write(b.path());
    let meta_path = trial_dir(&a.path().join(&t.rel_dir)).join(META_FILE);
    assert_eq!(TaskMeta::read(&meta_path).unwrap().scene, t.config.scene);
    let ds2 = Dataset::open(a.path()).unwrap();
    let t2 = ds2.lh_tasks(Split::All).unwrap().remove(0);
    assert_eq!(t2.config, t.config);
    assert_eq!(t2.record.as_ref().unwrap(), &rec);
    assert_eq!(ds2.trajectory(&t2).unwrap().len(), FOLDERS.len());
    let files = ds2.episode_files().unwrap();
    assert_eq!(
        files[0].1.entries[0].1.lh_task.gt_step().unwrap(),
        vec![4, 2]
    );
    let eps = ds2.episodes(Split::Test, true).unwrap();
    assert_eq!(eps.len(), 2);
    assert!(eps[1].expert_actions.is_some());
    // PNGs are RGBA as in the real data.
    let p = a
        .path()
        .join(&t.rel_dir)
        .join("success/trial_1/0_move_forward_for_vacuum cleaner/front.png");
    assert_eq!(image::open(&p).unwrap().color(), image::ColorType::Rgba8);
    // Same input, same bytes.
    for rel in [
        "episode_task/batch_7.json.gz",
        &format!("{}/success/trial_1/task.json", t.rel_dir),
    ] {
        assert_eq!(
            std::fs::read(a.path().join(rel)).unwrap(),
            std::fs::read(b.path().join(rel)).unwrap()
        );
    }
}

fn err_of<T: std::fmt::Debug>(r: anyhow::Result<T>) -> String {
    format!("{:#}", r.unwrap_err())
}

/// The miniature's task folder (`task/batch_7/2`) under `root`.
fn task_dir(root: &Path) -> std::path::PathBuf {
    root.join("task/batch_7/2")
}

/// A fresh temporary folder holding the miniature dataset (see [`miniature`]).
fn miniature_in_tempdir(action_1_0: &str) -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    miniature(tmp.path(), action_1_0);
    tmp
}

/// The error of listing all the LH tasks of the dataset at `root`.
fn lh_tasks_err(root: &Path) -> String {
    err_of(Dataset::open(root).unwrap().lh_tasks(Split::All))
}

/// The error of reading the trajectory of the first test task of the dataset at `root`.
fn trajectory_err(root: &Path) -> String {
    let ds = Dataset::open(root).unwrap();
    let t = ds.lh_tasks(Split::Test).unwrap().remove(0);
    err_of(ds.trajectory(&t))
}

#[test]
fn unknown_action_name_is_an_error_naming_the_path() {
    let tmp = miniature_in_tempdir("fly_up");
    let e = lh_tasks_err(tmp.path());
    assert!(e.contains("task.json") && e.contains("fly_up"), "{e}");

    let tmp = miniature_in_tempdir("move_forward");
    let trial = trial_of(tmp.path());
    std::fs::rename(
        trial.join("3_move_forward_for_kitchen_table"),
        trial.join("3_jump_for_kitchen_table"),
    )
    .unwrap();
    let e = trajectory_err(tmp.path());
    assert!(
        e.contains("3_jump_for_kitchen_table") && e.contains("trial_1"),
        "{e}"
    );
}

#[test]
fn truncated_json_is_an_error_naming_the_file() {
    let tmp = miniature_in_tempdir("move_forward");
    let cfg = task_dir(tmp.path()).join(INSTR).join("config.json");
    let text = std::fs::read_to_string(&cfg).unwrap();
    std::fs::write(&cfg, &text[..text.len() / 2]).unwrap();
    let e = lh_tasks_err(tmp.path());
    assert!(e.contains("config.json") && e.contains("EOF"), "{e}");

    // A missing field is named.
    std::fs::write(&cfg, text.replace("\"Robot\": \"stretch\",", "")).unwrap();
    let e = lh_tasks_err(tmp.path());
    assert!(e.contains("config.json") && e.contains("Robot"), "{e}");

    // A truncated gzip episode file.
    let gz = tmp.path().join("episode_task/batch_1.json.gz");
    let bytes = std::fs::read(&gz).unwrap();
    std::fs::write(&gz, &bytes[..bytes.len() / 2]).unwrap();
    let e = err_of(Dataset::open(tmp.path()).unwrap().episode_files());
    assert!(e.contains("batch_1.json.gz"), "{e}");
}

#[test]
fn missing_image_is_an_error_naming_the_path() {
    let tmp = miniature_in_tempdir("move_forward");
    let trial = trial_of(tmp.path());
    std::fs::remove_file(trial.join("2_stop_for_vacuum cleaner/left.png")).unwrap();
    let ds = Dataset::open(tmp.path()).unwrap();
    let t = ds.lh_tasks(Split::Test).unwrap().remove(0);
    let e = err_of(ds.trajectory(&t));
    assert!(e.contains("2_stop_for_vacuum cleaner/left.png"), "{e}");
    let e = err_of(io::read_views(&trial.join("2_stop_for_vacuum cleaner")));
    assert!(e.contains("left.png"), "{e}");
    // Missing folder count mismatch is reported too.
    std::fs::remove_dir_all(trial.join("4_stop_for_kitchen_table")).unwrap();
    let e = err_of(ds.trajectory(&t));
    assert!(
        e.contains("7 step folders") && e.contains("8 states"),
        "{e}"
    );
}

#[test]
fn not_a_dataset() {
    let tmp = tempfile::tempdir().unwrap();
    let e = err_of(Dataset::open(tmp.path()));
    assert!(e.contains("not an LH-VLN dataset"), "{e}");
}

/// The miniature's one expert trial folder under `root`.
fn trial_of(root: &Path) -> std::path::PathBuf {
    task_dir(root).join(INSTR).join("success/trial_1")
}

#[test]
fn a_step_folder_contradicting_task_json_is_an_error_naming_both() {
    let tmp = miniature_in_tempdir("move_forward");
    let trial = trial_of(tmp.path());
    // A valid action name, but not the one task.json gives this state.
    std::fs::rename(
        trial.join("1_turn_left_for_vacuum cleaner"),
        trial.join("1_turn_right_for_vacuum cleaner"),
    )
    .unwrap();
    let e = trajectory_err(tmp.path());
    assert!(
        e.contains("1_turn_right_for_vacuum cleaner")
            && e.contains("turn_left")
            && e.contains("task.json"),
        "{e}"
    );
}

#[cfg(unix)]
#[test]
fn a_task_folder_name_that_is_not_utf8_is_an_error_naming_it() {
    use std::os::unix::ffi::OsStrExt;
    let tmp = miniature_in_tempdir("move_forward");
    let n_dir = task_dir(tmp.path());
    let bad = n_dir.join(std::ffi::OsStr::from_bytes(b"Go to the \xff table"));
    std::fs::create_dir_all(&bad).unwrap();
    std::fs::copy(
        n_dir.join(INSTR).join("config.json"),
        bad.join("config.json"),
    )
    .unwrap();
    let e = lh_tasks_err(tmp.path());
    assert!(
        e.contains("not valid UTF-8") && e.contains("batch_7/2"),
        "{e}"
    );
}

#[cfg(unix)]
#[test]
fn a_symlinked_task_folder_is_read_like_a_real_one_and_a_dangling_link_is_named() {
    let tmp = miniature_in_tempdir("move_forward");
    let n_dir = task_dir(tmp.path());
    let elsewhere = tmp.path().join("elsewhere");
    std::fs::rename(n_dir.join(INSTR), &elsewhere).unwrap();
    std::os::unix::fs::symlink(&elsewhere, n_dir.join(INSTR)).unwrap();
    let ds = Dataset::open(tmp.path()).unwrap();
    let tasks = ds.lh_tasks(Split::Test).unwrap();
    assert_eq!(tasks.len(), 1);
    assert_eq!(ds.trajectory(&tasks[0]).unwrap().len(), FOLDERS.len());
    std::os::unix::fs::symlink(tmp.path().join("nowhere"), n_dir.join("Go nowhere")).unwrap();
    let e = err_of(ds.lh_tasks(Split::All));
    assert!(
        e.contains("Go nowhere") && e.contains("symbolic link"),
        "{e}"
    );
}
