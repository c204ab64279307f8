//! Helpers shared by the CLI tests: run the built `fantasyvln` binary and check its exit status.
// Each test binary compiles this module and uses only some of it.
#![allow(dead_code)]

use std::process::{Command, Output};

/// The binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_fantasyvln"))
}

/// Runs `fantasyvln args...` and asserts success, showing stdout and stderr otherwise.
pub fn run(args: &[&str]) -> Output {
    let out = bin().args(args).output().expect("running fantasyvln");
    assert!(
        out.status.success(),
        "fantasyvln {} failed:\nstdout:\n{}\nstderr:\n{}",
        args.join(" "),
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    out
}

/// Runs `fantasyvln args...`, asserts failure, and returns its stderr.
pub fn run_err(args: &[&str]) -> String {
    let out = bin().args(args).output().expect("running fantasyvln");
    assert!(
        !out.status.success(),
        "fantasyvln {} should fail",
        args.join(" ")
    );
    String::from_utf8_lossy(&out.stderr).to_string()
}

/// `fantasyvln sim gen --out dir extra...`, asserting success.
pub fn sim_gen(dir: &std::path::Path, extra: &[&str]) -> Output {
    let mut args = vec!["sim", "gen", "--out", dir.to_str().expect("a UTF-8 path")];
    args.extend_from_slice(extra);
    run(&args)
}

/// `fantasyvln sim gen` of `scenes` x `tasks` tasks from `seed` into `dir`, with `extra` flags
/// (`--size`, `--preset`, ...), asserting success.
pub fn gen_dataset(dir: &std::path::Path, scenes: u32, tasks: u32, seed: u64, extra: &[&str]) {
    let (scenes, tasks, seed) = (scenes.to_string(), tasks.to_string(), seed.to_string());
    let mut args = vec![
        "--scenes",
        &scenes,
        "--tasks-per-scene",
        &tasks,
        "--seed",
        &seed,
    ];
    args.extend_from_slice(extra);
    sim_gen(dir, &args);
}

/// The arguments of `fantasyvln eval` of every episode (`--split all`) of `data` by `agent`
/// into `out`; callers append their own flags.
pub fn eval_args<'a>(data: &'a str, agent: &'a str, out: &'a str) -> Vec<&'a str> {
    vec![
        "eval", "--data", data, "--split", "all", "--agent", agent, "--out", out,
    ]
}

/// The arguments of `fantasyvln prepare` of every task (`--split all`) of `data` into the
/// sample store `out`; callers append their own flags.
pub fn prepare_args<'a>(data: &'a str, out: &'a str) -> Vec<&'a str> {
    vec!["prepare", "--data", data, "--split", "all", "--out", out]
}

/// Replaces `from` by `to` in the text file at `path`, asserting that `from` occurs (so a
/// fixture that changed shape fails here, not as a puzzling pass).
pub fn replace_in_file(path: &std::path::Path, from: &str, to: &str) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(
        text.contains(from),
        "{} has no {from:?}: the fixture changed shape",
        path.display()
    );
    std::fs::write(path, text.replace(from, to)).unwrap();
}

/// The tiny training plan of the end-to-end tests (`quickstart`, `ablation`): five houses of
/// one task each and two training trajectories; callers add the steps and the CoT schedule.
pub const TINY_PLAN: [&str; 6] = [
    "--scenes",
    "5",
    "--tasks-per-scene",
    "1",
    "--train-trajectories",
    "2",
];
