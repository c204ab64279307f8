//! `fantasyvln report` end to end (issue 19, "What it must show"): a tiny embedded dataset, the
//! oracle and random agents evaluated on it, a tiny `metrics.jsonl`; the page is opened in
//! headless Chromium, which must log no console message, and its screenshot must show the metric
//! table, the training curves and an episode's map and views where the DOM puts them. The page
//! weighs at most the stated budget. Also: a task-folder dataset without the simulator, a CoT
//! record with imagined views decoded by the domain VAR tokenizer, and bad input.

use std::path::{Path, PathBuf};
use std::process::Command;

use serde_json::{json, Value};

mod common;
use common::{run, run_err};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Window of the browser checks: tall enough that the first episode's views are in view.
const WINDOW: (u32, u32) = (1280, 4000);

/// A tiny dataset (3 scenes x 2 tasks, 64-px views) with oracle and random results.
fn tiny_eval(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    let data = dir.join("data");
    common::gen_dataset(&data, 3, 2, 11, &["--size", "64", "--preset", "small"]);
    let mut out = Vec::new();
    for agent in ["oracle", "random"] {
        let r = dir.join(format!("results_{agent}.jsonl"));
        let mut args = common::eval_args(s(&data), agent, s(&r));
        args.extend(["--seed", "3", "--jobs", "2", "--json"]);
        run(&args);
        out.push(r);
    }
    (data, out.remove(0), out.remove(0))
}

/// A 30-iteration `metrics.jsonl` with every field the trainer writes.
fn tiny_run(dir: &Path) -> PathBuf {
    let run_dir = dir.join("run");
    std::fs::create_dir_all(&run_dir).unwrap();
    let mut text = String::new();
    for step in 1..=30 {
        let t = step as f64;
        let mode = |base: f64, cot: bool| {
            json!({"loss": base / t.sqrt(), "token_acc": 0.5, "action_acc": 1.0 - 0.5 / t.sqrt(),
                   "stop_recall": (t / 30.0).min(1.0), "stop_targets": 2,
                   "align": if cot { json!(0.5 / t) } else { Value::Null },
                   "align_kl": if cot { json!(0.2 / t) } else { Value::Null }})
        };
        let rec = json!({"step": step, "lr": 1e-3 * (1.0 - t / 31.0), "loss": 6.0 / t.sqrt(),
            "align": 0.5 / t, "align_kl": 0.2 / t,
            "modes": {"non_cot": mode(1.0, false), "t_cot": mode(1.5, true),
                      "v_cot": mode(2.0, true), "mm_cot": mode(2.5, true)},
            "grad_norms": [1.0], "samples_per_s": 20.0 + (t % 3.0)});
        text.push_str(&format!("{rec}\n"));
    }
    std::fs::write(run_dir.join("metrics.jsonl"), text).unwrap();
    run_dir
}

/// Opens `url` in headless Chromium (Debian's `chromium`; CI installs it) with `action`
/// (`--dump-dom` or `--screenshot=F`), asserts that it succeeded and that the page logged no
/// console message (any message, error or uncaught exception), and returns its stdout.
fn browse(url: &str, action: &str) -> Vec<u8> {
    let found = Command::new("chromium").arg("--version").output();
    assert!(
        found.is_ok_and(|o| o.status.success()),
        "these checks need headless Chromium: apt-get install -y --no-install-recommends chromium"
    );
    let out = Command::new("chromium")
        .args([
            "--headless",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
            &format!("--window-size={},{}", WINDOW.0, WINDOW.1),
            "--enable-logging=stderr",
            "--v=0",
            action,
            url,
        ])
        .output()
        .unwrap();
    assert!(out.status.success(), "chromium {action} failed");
    let console: Vec<String> = String::from_utf8_lossy(&out.stderr)
        .lines()
        .filter(|l| l.contains(":CONSOLE") || l.contains("Uncaught"))
        .map(str::to_string)
        .collect();
    assert_eq!(console, Vec::<String>::new(), "console output of {action}");
    out.stdout
}

/// A copy of the page with a probe appended: after the page's own script ran, it writes the
/// layout boxes of the parts to check, and what the outcome filter does, into attributes of
/// `<body>` (attributes do not move anything, so the screenshot's layout is the same).
fn probed_copy(page: &Path, dir: &Path) -> PathBuf {
    let html = std::fs::read_to_string(page).unwrap();
    let probe = r#"<script>
(function () {
  function box(sel) {
    var el = document.querySelector(sel);
    if (!el) { return null; }
    var r = el.getBoundingClientRect();
    return [Math.round(r.left), Math.round(r.top), Math.round(r.width), Math.round(r.height)];
  }
  var boxes = {
    table: box('#metrics'),
    chart: box('#training svg.chart'),
    map: box('section.episode svg.map'),
    views: box('section.episode img.views'),
    distance: box('section.episode figure svg.chart')
  };
  document.body.setAttribute('data-boxes', JSON.stringify(boxes));
  document.body.setAttribute('data-count', document.getElementById('f-count').textContent);
  var ok = document.getElementById('f-ok');
  ok.value = '1';
  ok.dispatchEvent(new Event('change'));
  var visible = Array.prototype.filter.call(document.querySelectorAll('section.episode'),
    function (s) { return !s.hidden; }).length;
  document.body.setAttribute('data-filtered', visible + ' ' + document.getElementById('f-count').textContent);
  ok.value = 'all';
  ok.dispatchEvent(new Event('change'));
})();
</script></body>"#;
    let out = dir.join("probed.html");
    std::fs::write(&out, html.replacen("</body>", probe, 1)).unwrap();
    out
}

/// The value of attribute `name` of `<body>` in a dumped DOM.
fn body_attr(dom: &str, name: &str) -> String {
    let key = format!("{name}=\"");
    let at = dom
        .find(&key)
        .unwrap_or_else(|| panic!("no {name} on <body> in the dumped DOM"));
    let rest = &dom[at + key.len()..];
    rest[..rest.find('"').unwrap()]
        .replace("&quot;", "\"")
        .replace("&amp;", "&")
}

/// Pixel statistics of a box of the screenshot: distinct colours (coarsely binned), share of
/// dark pixels, pixels close to `rgb`.
fn region(img: &image::RgbImage, b: [i64; 4], near: [u8; 3]) -> (usize, f64, usize) {
    let [x, y, w, h] = b;
    assert!(w > 0 && h > 0, "empty box {b:?}");
    assert!(
        x >= 0 && y >= 0 && x + w <= img.width() as i64 && y + h <= img.height() as i64,
        "box {b:?} lies outside the {}x{} screenshot",
        img.width(),
        img.height()
    );
    let mut bins = std::collections::HashSet::new();
    let (mut dark, mut close) = (0usize, 0usize);
    for py in y..y + h {
        for px in x..x + w {
            let p = img.get_pixel(px as u32, py as u32).0;
            bins.insert([p[0] / 16, p[1] / 16, p[2] / 16]);
            if p.iter().map(|&c| c as u32).sum::<u32>() < 3 * 90 {
                dark += 1;
            }
            if p.iter().zip(near).all(|(&a, b)| a.abs_diff(b) < 40) {
                close += 1;
            }
        }
    }
    (bins.len(), dark as f64 / (w * h) as f64, close)
}

#[test]
fn report_of_a_tiny_run_renders_in_headless_chromium() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, oracle, random) = tiny_eval(tmp.path());
    let run_dir = tiny_run(tmp.path());
    let page = tmp.path().join("report.html");
    let episodes_per_file = 2;
    let out = run(&[
        "report",
        "--run",
        s(&run_dir),
        "--results",
        s(&oracle),
        s(&random),
        "--data",
        s(&data),
        "--episodes",
        &episodes_per_file.to_string(),
        "--out",
        s(&page),
    ]);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("wrote") && stdout.contains("4 episodes"),
        "{stdout}"
    );

    // Weight: the stated budget for N episodes; self-contained.
    let html = std::fs::read_to_string(&page).unwrap();
    let n = 2 * episodes_per_file;
    let budget =
        report::BASE_BUDGET_BYTES + report::RUN_BUDGET_BYTES + n * report::EPISODE_BUDGET_BYTES;
    assert!(
        html.len() <= budget,
        "the page weighs {} bytes, over the budget of {budget} for {n} episodes",
        html.len()
    );
    for remote in [
        "src=\"http",
        "href=\"http",
        "<link",
        "<script src",
        "url(http",
        "@import",
    ] {
        assert!(
            !html.contains(remote),
            "the page fetches something: {remote}"
        );
    }
    assert_eq!(html.matches("<section class=\"episode\"").count(), n);
    assert_eq!(
        html.matches("<p class=\"instr\">").count(),
        n,
        "instructions"
    );

    // The browser: the DOM after the scripts ran (boxes, filter), then the screenshot.
    let probed = probed_copy(&page, tmp.path());
    let url = format!("file://{}", probed.display());
    let dom_text = String::from_utf8_lossy(&browse(&url, "--dump-dom")).to_string();
    assert_eq!(
        body_attr(&dom_text, "data-count"),
        "4 shown",
        "the filter script ran"
    );
    // Only the oracle's episodes succeed on every subtask.
    assert_eq!(body_attr(&dom_text, "data-filtered"), "2 2 shown");
    let boxes: Value = serde_json::from_str(&body_attr(&dom_text, "data-boxes")).unwrap();

    let shot = tmp.path().join("shot.png");
    browse(&url, &format!("--screenshot={}", shot.display()));
    let img = image::open(&shot).unwrap().to_rgb8();
    assert_eq!(img.dimensions(), WINDOW);
    let get = |k: &str| -> [i64; 4] {
        let v = boxes[k]
            .as_array()
            .unwrap_or_else(|| panic!("no {k} on the page: {boxes}"));
        [0, 1, 2, 3].map(|i| v[i].as_i64().unwrap())
    };
    // The table: text (dark pixels) on white.
    let (_, dark, _) = region(&img, get("table"), [0, 0, 0]);
    assert!(dark > 0.03, "metric table: {dark:.3} dark");
    // A training chart: coloured lines.
    let (colours, _, _) = region(&img, get("chart"), [0, 114, 178]);
    assert!(colours >= 4, "training chart: {colours} colours");
    // The map: the house in many colours and the agent's path in red.
    let (colours, _, red) = region(&img, get("map"), [224, 48, 30]);
    assert!(
        colours >= 12 && red >= 30,
        "map: {colours} colours, {red} path pixels"
    );
    // The first step's three views: a rendered scene, not a blank box.
    let (colours, _, _) = region(&img, get("views"), [0, 0, 0]);
    assert!(colours >= 20, "views: {colours} colours");
    let (colours, _, _) = region(&img, get("distance"), [0, 114, 178]);
    assert!(colours >= 3, "distance chart: {colours} colours");
}

#[test]
fn task_folders_cot_records_and_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let (data, oracle, _) = tiny_eval(tmp.path());

    // LH-VLN task folders without the simulator's parameters: the expert's path and views.
    let folders = tmp.path().join("folders");
    let cp = Command::new("cp")
        .args(["-r", s(&data), s(&folders)])
        .status()
        .unwrap();
    assert!(cp.success());
    std::fs::remove_file(folders.join("fantasyvln_sim.json")).unwrap();
    let page = tmp.path().join("folders.html");
    run(&[
        "report",
        "--results",
        s(&oracle),
        "--data",
        s(&folders),
        "--episodes",
        "1",
        "--out",
        s(&page),
    ]);
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains("the expert&#39;s views") || html.contains("the expert's views"));
    assert!(
        html.contains("polyline class=\"expert\"") && !html.contains("polyline class=\"agent\"")
    );

    // A CoT record: reasoning text, imagined views decoded by the VAR tokenizer beside the real
    // future views, and a summary interval.
    let first = std::fs::read_to_string(&oracle).unwrap();
    let mut rec: Value = serde_json::from_str(first.lines().next().unwrap()).unwrap();
    let var = |n: usize| -> String { (0..n).map(|i| format!("<|{}|>", (i * 37) % 1024)).collect() };
    rec["agent"] = json!("fantasyvln-mm_cot");
    rec["cot_calls"] = json!([{"step": 0, "text": format!(
        "<think>The book should be on the kitchen shelf.</think><var>{}</var><var>{}</var><answer><|right|><|right|></answer>", var(30), var(16))}]);
    let cot = tmp.path().join("results_mm_cot.jsonl");
    std::fs::write(&cot, format!("{rec}\n")).unwrap();
    let summary = tmp.path().join("summary.json");
    std::fs::write(
        &summary,
        json!({"agents": {"mm_cot": {"ISR_ci": [0.25, 0.75]}}}).to_string(),
    )
    .unwrap();
    let vqvae =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../assets/var_domain/vqvae.safetensors");
    let page = tmp.path().join("cot.html");
    run(&[
        "report",
        "--results",
        s(&cot),
        "--data",
        s(&data),
        "--summary",
        s(&summary),
        "--vqvae",
        s(&vqvae),
        "--out",
        s(&page),
    ]);
    let html = std::fs::read_to_string(&page).unwrap();
    assert!(html.contains("The book should be on the kitchen shelf."));
    assert_eq!(
        html.matches("class=\"imagined\"").count(),
        1,
        "30 tokens decode"
    );
    assert!(
        html.contains("16 tokens, not decoded"),
        "scale 4 alone is not a prefix of the schedule"
    );
    assert_eq!(
        html.matches("class=\"real\"").count(),
        2,
        "the real future views"
    );
    assert!(html.contains("[25.0, 75.0]"), "the ISR interval");

    // Bad input names what is wrong.
    let e = run_err(&["report", "--out", s(&page)]);
    assert!(e.contains("--run") && e.contains("--results"), "{e}");
    let e = run_err(&["report", "--results", s(&tmp.path().join("nope.jsonl"))]);
    assert!(e.contains("nope.jsonl"), "{e}");
    let e = run_err(&["report", "--run", s(tmp.path()), "--out", s(&page)]);
    assert!(e.contains("metrics.jsonl"), "{e}");
    let e = run_err(&[
        "report",
        "--results",
        s(&oracle),
        "--view-px",
        "4",
        "--out",
        s(&page),
    ]);
    assert!(e.contains("view size 4"), "{e}");
}
