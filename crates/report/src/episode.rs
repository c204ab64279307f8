//! One episode of one results file as a page section: the instruction and its subtasks with
//! how each ended, the map with the expert and agent paths, the distance to the current target
//! over time, the step-by-step views with the action taken, and the explicit reasoning of CoT
//! calls (imagined views next to the real ones) — each part when the inputs allow it.

use std::collections::BTreeSet;
use std::fmt::Write;

use lhvln::eval::recorded_trace;
use lhvln::{Action, Episode, EpisodeRecord};
use plot::Series;
use serde_json::Value;

use crate::cot::{calls, CotCall, Imagination};
use crate::html::{esc, num};
use crate::images::{fit, jpeg_uri, strip};
use crate::map::{house_background, map_svg, Frame, MapLayers};
use crate::replay::{replay, Trace, SUCCESS_DISTANCE};
use crate::select::shown_steps;
use crate::source::DataSource;
use crate::svg::{LineChart, Marker};
use crate::ReportOptions;

/// Which record to draw and where it sits on the page.
pub struct EpisodeInput<'a> {
    /// Position on the page (the section id is `ep-<index>`).
    pub index: usize,
    /// Index of its results file (the agent filter).
    pub set: usize,
    /// Label of its results file.
    pub label: &'a str,
    /// The record.
    pub record: &'a EpisodeRecord,
}

/// The section and its row in the episode list.
pub struct RenderedEpisode {
    /// `<section class="episode">`.
    pub section: String,
    /// `<tr>` of the episode list.
    pub row: String,
}

/// 1-based index of the first failed subtask, 0 when every one succeeded.
pub fn first_failed(r: &EpisodeRecord) -> usize {
    r.successes.iter().position(|s| !s).map_or(0, |k| k + 1)
}

fn action_name(a: Action) -> &'static str {
    match a {
        Action::Stop => "stop",
        Action::TurnLeft => "turn left",
        Action::MoveForward => "forward",
        Action::TurnRight => "turn right",
    }
}

fn target_name(ep: Option<&Episode>, k: usize) -> String {
    match ep.and_then(|e| e.targets.get(k)) {
        Some(t) if t.region_name.is_empty() => t.category.clone(),
        Some(t) => format!("{} in the {}", t.category, t.region_name),
        None => format!("subtask {}", k + 1),
    }
}

/// Evenly chosen calls, at most `cap`.
fn pick_calls(all: Vec<CotCall>, cap: usize) -> Vec<CotCall> {
    if all.len() <= cap {
        return all;
    }
    let n = all.len();
    let keep: BTreeSet<usize> = (0..cap).map(|k| k * (n - 1) / (cap - 1).max(1)).collect();
    all.into_iter()
        .enumerate()
        .filter(|(i, _)| keep.contains(i))
        .map(|(_, c)| c)
        .collect()
}

/// Renders one record.
pub fn render_episode(
    input: &EpisodeInput,
    mut data: Option<&mut DataSource>,
    opts: &ReportOptions,
    imagination: Option<&dyn Imagination>,
) -> anyhow::Result<RenderedEpisode> {
    let r = input.record;
    let ep: Option<Episode> = data.as_ref().and_then(|d| d.episode(&r.episode).cloned());
    let cot = pick_calls(calls(r)?, opts.max_calls);
    let mut notes: Vec<String> = Vec::new();

    // Replay (embedded simulator datasets with a recorded trace).
    let mut trace: Option<Trace> = None;
    let mut world = None;
    if let (Some(d), Some(e)) = (data.as_deref_mut(), ep.as_ref()) {
        match (d.world(&e.scene)?, recorded_trace(r)?) {
            (Some(w), Some((start, actions))) => {
                let stops: Vec<usize> = actions
                    .iter()
                    .enumerate()
                    .filter(|(_, a)| **a == Action::Stop)
                    .map(|(i, _)| i)
                    .collect();
                let mut render: BTreeSet<usize> =
                    shown_steps(actions.len(), &stops, opts.max_steps)
                        .into_iter()
                        .collect();
                for c in &cot {
                    render.extend((0..c.imagined.len()).map(|j| c.step + 1 + j));
                }
                let t = replay(w.clone(), e, r, start, &actions, &render, opts.view_px)?;
                if let Some(m) = &t.mismatch {
                    notes.push(format!(
                        "The replay disagrees with the record ({m}): the dataset or the simulator changed since the evaluation; the paths and views below are the replay's."
                    ));
                }
                trace = Some(t);
                world = Some(w);
            }
            (Some(w), None) => {
                notes.push("The record carries no action trace (evaluated before `start_pose` and `action_trace` were recorded): no agent path or views.".into());
                world = Some(w);
            }
            (None, _) => notes.push(
                "Not an embedded-simulator dataset: the agent's path and views cannot be replayed; the expert's are shown."
                    .into(),
            ),
        }
    } else if data.is_none() {
        notes.push("No --data given: the record's figures only.".into());
    } else {
        notes.push(format!(
            "Episode {:?} is not in the dataset given with --data.",
            r.episode
        ));
    }

    let n = r.successes.len();
    let ok = r.successes.iter().filter(|s| **s).count();
    let failed = first_failed(r);
    let actions = r.extra.get("actions").and_then(Value::as_u64);
    let mut s = format!(
        r#"<section class="episode" id="ep-{}" data-set="{}" data-ok="{}" data-failed="{failed}"><h3><span class="agent">{}</span> · {} · <span class="{}">{ok}/{n} subtasks</span>{}</h3>"#,
        input.index,
        input.set,
        u8::from(ok == n),
        esc(input.label),
        esc(&r.episode),
        if ok == n { "good" } else { "bad" },
        actions
            .map(|a| format!(" · {a} actions"))
            .unwrap_or_default()
    );
    if let Some(e) = &ep {
        let _ = write!(s, r#"<p class="instr">{}</p>"#, esc(&e.instruction));
    }
    for note in &notes {
        let _ = write!(s, r#"<p class="note">{}</p>"#, esc(note));
    }
    for key in ["parse_failures", "last_unparsed_answer"] {
        if let Some(v) = r.extra.get(key) {
            let v = v
                .as_str()
                .map(str::to_string)
                .unwrap_or_else(|| v.to_string());
            let _ = write!(s, r#"<p class="note">{key}: {}</p>"#, esc(&v));
        }
    }
    s.push_str(&subtask_list(r, ep.as_ref(), trace.as_ref()));

    // Map and distance chart.
    s.push_str(r#"<div class="ep-top">"#);
    let mut frame: Option<Frame> = None;
    if let (Some(d), Some(e)) = (data.as_deref_mut(), ep.as_ref()) {
        let expert = d.expert_path(e)?;
        let agent: Vec<(f64, f64)> = trace
            .as_ref()
            .map(|t| t.states.iter().map(|st| (st.x, st.z)).collect())
            .unwrap_or_default();
        let stops: Vec<_> = trace
            .as_ref()
            .map(|t| {
                t.stops
                    .iter()
                    .map(|st| (*st, (t.states[st.step].x, t.states[st.step].z)))
                    .collect()
            })
            .unwrap_or_default();
        let (f, bg, targets) = match &world {
            Some(w) => {
                let mut targets = Vec::new();
                for t in &e.targets {
                    let cells = w.target_cells(&t.category, &t.region)?;
                    targets.push(w.house.grid.center_of(cells[0]));
                }
                let (f, bg) = house_background(w, &targets)?;
                (f, Some(bg), targets)
            }
            None => (Frame::around(expert.iter().copied()), None, Vec::new()),
        };
        if !expert.is_empty() || world.is_some() {
            let layers = MapLayers {
                expert: &expert,
                agent: &agent,
                stops: &stops,
                targets: &targets,
            };
            let _ = write!(
                s,
                r#"<figure>{}<figcaption><span class="k" style="color:{}">▬ expert</span> <span class="k" style="color:{}">— agent</span> ● start ■ stop (green: success){}</figcaption></figure>"#,
                map_svg(&f, bg.as_deref(), &layers),
                crate::map::EXPERT,
                crate::map::AGENT,
                if targets.is_empty() {
                    ""
                } else {
                    "; rings: targets 1, 2, ... (1 m radius)"
                }
            );
            frame = Some(f);
        }
    }
    if let Some(t) = &trace {
        s.push_str(&distance_chart(t, r));
    }
    s.push_str("</div>");

    // Step views.
    if let Some(t) = &trace {
        s.push_str(&agent_steps(t, frame.as_ref(), opts)?);
        if !cot.is_empty() {
            s.push_str(&cot_calls(&cot, Some(t), opts, imagination)?);
        }
    } else {
        if let (Some(d), Some(e)) = (data.as_deref(), ep.as_ref()) {
            if world.is_none() {
                s.push_str(&expert_steps(d, e, opts)?);
            }
        }
        if !cot.is_empty() {
            s.push_str(&cot_calls(&cot, None, opts, imagination)?);
        }
    }
    s.push_str("</section>");

    let row = format!(
        r##"<tr data-set="{}" data-ok="{}" data-failed="{failed}"><td><a href="#ep-{}">{}</a></td><td>{}</td><td class="{}">{ok}/{n}</td><td>{}</td><td>{}</td></tr>"##,
        input.set,
        u8::from(ok == n),
        input.index,
        esc(&r.episode),
        esc(input.label),
        if ok == n { "good" } else { "bad" },
        if failed == 0 {
            "–".to_string()
        } else {
            failed.to_string()
        },
        actions.map(|a| a.to_string()).unwrap_or_default()
    );
    Ok(RenderedEpisode { section: s, row })
}

/// The subtasks and how each ended (from the record; the stop's step from the replay).
fn subtask_list(r: &EpisodeRecord, ep: Option<&Episode>, trace: Option<&Trace>) -> String {
    let mut s = String::from(r#"<ol class="subtasks">"#);
    for k in 0..r.successes.len() {
        let stop = trace.and_then(|t| t.stops.iter().find(|st| st.stage == k));
        let ended = match (stop, r.navigation_errors.get(k)) {
            (Some(st), _) => format!(
                "stopped at step {}, {} m from it",
                st.step,
                num(st.distance, 2)
            ),
            (None, Some(d)) if trace.is_some() => {
                format!("not stopped: budget spent {} m from it", num(*d, 2))
            }
            (None, Some(d)) => format!("ended {} m from it", num(*d, 2)),
            (None, None) => "never reached".to_string(),
        };
        let ok = r.successes[k];
        let _ = write!(
            s,
            r#"<li><b>{}</b>: <span class="{}">{}</span> — {ended}; {} steps (expert {}){}{}</li>"#,
            esc(&target_name(ep, k)),
            if ok { "good" } else { "bad" },
            if ok { "✓ success" } else { "✗ failed" },
            r.navigation_steps
                .get(k)
                .map(|x| x.to_string())
                .unwrap_or_else(|| "–".into()),
            r.gt_step.get(k).copied().unwrap_or(0),
            r.gt_path
                .get(k)
                .map(|d| format!(", started {} m away", num(*d, 2)))
                .unwrap_or_default(),
            if r.oracle_successes.get(k) == Some(&true) && !ok {
                ", passed within 1 m"
            } else {
                ""
            }
        );
    }
    s.push_str("</ol>");
    s
}

/// Distance to the current target after every action, the stops marked.
fn distance_chart(t: &Trace, r: &EpisodeRecord) -> String {
    let mut c = LineChart::new(
        "distance to the current target",
        "step",
        "geodesic distance (m)",
        440,
        230,
    );
    c.y_from_zero = true;
    c.series.push(Series::new(
        "distance",
        t.states
            .iter()
            .enumerate()
            .map(|(i, st)| (i as f64, st.distance))
            .collect(),
    ));
    c.rules
        .push((SUCCESS_DISTANCE, "success radius (1 m)".into()));
    for (k, st) in t.stops.iter().enumerate() {
        c.markers.push(Marker {
            x: st.step as f64,
            y: Some(st.distance),
            color: if st.success { "#16a34a" } else { "#dc2626" }.into(),
            label: format!(
                "stop {} at step {}: {} m, {}",
                k + 1,
                st.step,
                num(st.distance, 2),
                if r.successes.get(st.stage) == Some(&true) {
                    "success"
                } else {
                    "failed"
                }
            ),
        });
    }
    format!("<figure>{}</figure>", c.render())
}

/// The step cards of a replayed episode.
fn agent_steps(t: &Trace, frame: Option<&Frame>, opts: &ReportOptions) -> anyhow::Result<String> {
    let stops: Vec<usize> = t.stops.iter().map(|s| s.step).collect();
    let shown = shown_steps(t.actions.len(), &stops, opts.max_steps);
    let mut s = format!(
        r#"<h4>views (left · front · right) at {} of {} states</h4><div class="steps">"#,
        shown.len(),
        t.states.len()
    );
    for i in shown {
        let Some(v) = t.views.get(&i) else { continue };
        let st = t.states[i];
        let (act, class) = match t.actions.get(i) {
            Some(Action::Stop) => {
                let ok = t
                    .stops
                    .iter()
                    .find(|x| x.step == i)
                    .is_some_and(|x| x.success);
                (
                    "stop",
                    if ok {
                        "step stop good"
                    } else {
                        "step stop bad"
                    },
                )
            }
            Some(a) => (action_name(*a), "step"),
            None => ("end", "step"),
        };
        let (px, py) = frame.map(|f| f.px((st.x, st.z))).unwrap_or((-20.0, -20.0));
        let _ = write!(
            s,
            r#"<figure class="{class}" data-x="{px:.1}" data-y="{py:.1}"><img class="views" src="{}" width="{}" height="{}" alt="views at step {i}"><figcaption>#{i} <b>{act}</b> · subtask {} · {} m</figcaption></figure>"#,
            jpeg_uri(&strip(v, opts.view_px), opts.jpeg_quality)?,
            3 * opts.view_px + 4,
            opts.view_px,
            st.stage + 1,
            num(st.distance, 2)
        );
    }
    s.push_str("</div>");
    Ok(s)
}

/// The expert trajectory's views from the task folder (no simulator to replay the agent).
fn expert_steps(d: &DataSource, e: &Episode, opts: &ReportOptions) -> anyhow::Result<String> {
    let Some(states) = d.expert_states(e) else {
        return Ok(String::new());
    };
    let shown = shown_steps(states.saturating_sub(1), &[], opts.max_steps);
    let views = d.expert_views(e, &shown)?;
    let mut s = format!(
        r#"<h4>the expert's views (left · front · right) at {} of {states} states, from the task folder</h4><div class="steps">"#,
        views.len()
    );
    for (i, a, v) in views {
        let _ = write!(
            s,
            r#"<figure class="step"><img class="views" src="{}" width="{}" height="{}" alt="expert views at state {i}"><figcaption>#{i} <b>{}</b></figcaption></figure>"#,
            jpeg_uri(&strip(&v, opts.view_px), opts.jpeg_quality)?,
            3 * opts.view_px + 4,
            opts.view_px,
            a.map(action_name).unwrap_or("end")
        );
    }
    s.push_str("</div>");
    Ok(s)
}

/// The explicit CoT calls: reasoning, imagined views (decoded when a decoder is given) next to
/// the real front views after each of the call's actions, and the answer.
fn cot_calls(
    calls: &[CotCall],
    trace: Option<&Trace>,
    opts: &ReportOptions,
    imagination: Option<&dyn Imagination>,
) -> anyhow::Result<String> {
    let side = opts.view_px;
    let mut s = format!(
        r#"<h4>reasoning of {} model calls</h4><div class="calls">"#,
        calls.len()
    );
    for c in calls {
        let _ = write!(s, r#"<div class="call"><b>call at step {}</b>"#, c.step);
        if !c.think.is_empty() {
            let _ = write!(s, r#"<p class="think">{}</p>"#, esc(&c.think));
        }
        if !c.imagined.is_empty() {
            s.push_str(r#"<table class="imag"><tr><th></th>"#);
            for j in 0..c.imagined.len() {
                let _ = write!(s, "<th>+{}</th>", j + 1);
            }
            s.push_str("</tr><tr><th>imagined</th>");
            for toks in &c.imagined {
                let cell = match imagination.map(|im| im.decode(toks)) {
                    Some(Ok(img)) => format!(
                        r#"<img class="imagined" src="{}" width="{side}" height="{side}" alt="imagined view">"#,
                        jpeg_uri(&fit(&img, side), opts.jpeg_quality)?
                    ),
                    Some(Err(e)) => format!(
                        r#"<span class="note">{} tokens, not decoded: {}</span>"#,
                        toks.len(),
                        esc(&format!("{e:#}"))
                    ),
                    None => format!(
                        r#"<span class="note">{} VAR tokens (no decoder given)</span>"#,
                        toks.len()
                    ),
                };
                let _ = write!(s, "<td>{cell}</td>");
            }
            s.push_str("</tr><tr><th>real</th>");
            for j in 0..c.imagined.len() {
                let cell = match trace.and_then(|t| t.views.get(&(c.step + 1 + j))) {
                    Some(v) => format!(
                        r#"<img class="real" src="{}" width="{side}" height="{side}" alt="real front view">"#,
                        jpeg_uri(&fit(&v.front, side), opts.jpeg_quality)?
                    ),
                    None => "–".to_string(),
                };
                let _ = write!(s, "<td>{cell}</td>");
            }
            s.push_str("</tr></table>");
        }
        let _ = write!(
            s,
            r#"<p class="answer">answer: {}</p></div>"#,
            if c.answer.is_empty() {
                "(no action parsed)".to_string()
            } else {
                esc(&c.answer.join(" "))
            }
        );
    }
    s.push_str("</div>");
    Ok(s)
}
