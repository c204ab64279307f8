//! The page around the parts: document head with the inlined style, the header naming the
//! inputs, the episode filters and list, and the inlined script (filters; the map cursor that
//! follows the step under the pointer). Nothing is fetched at view time.

use std::fmt::Write;

use crate::html::esc;

const CSS: &str = include_str!("../assets/page.css");
const JS: &str = include_str!("../assets/page.js");

/// `<!doctype html>` up to and including the opening `<body>` and the header.
pub fn head(title: &str, meta_lines: &[String]) -> String {
    let mut s = format!(
        r#"<!doctype html><html lang="en"><head><meta charset="utf-8"><meta name="viewport" content="width=device-width"><title>{}</title><style>{CSS}</style></head><body><header><h1>{}</h1>"#,
        esc(title),
        esc(title)
    );
    for l in meta_lines {
        let _ = write!(s, r#"<p class="meta">{l}</p>"#);
    }
    s.push_str("</header>");
    s
}

/// A section with a heading around `body` (already HTML).
pub fn section(id: &str, title: &str, body: &str) -> String {
    format!(
        r#"<section id="{id}"><h2>{}</h2>{body}</section>"#,
        esc(title)
    )
}

/// The episode filters: by results file (`labels`), by outcome, by first failed subtask.
pub fn filters(labels: &[String], max_subtasks: usize) -> String {
    let mut s = String::from(
        r#"<div class="filters"><label>results <select id="f-set"><option value="all">all</option>"#,
    );
    for (i, l) in labels.iter().enumerate() {
        let _ = write!(s, r#"<option value="{i}">{}</option>"#, esc(l));
    }
    s.push_str(r#"</select></label><label>outcome <select id="f-ok"><option value="all">all</option><option value="1">every subtask succeeded</option><option value="0">a subtask failed</option></select></label><label>first failed subtask <select id="f-failed"><option value="all">any</option><option value="0">none</option>"#);
    for k in 1..=max_subtasks {
        let _ = write!(s, r#"<option value="{k}">{k}</option>"#);
    }
    s.push_str(r#"</select></label><span id="f-count"></span></div>"#);
    s
}

/// The episode list around its rows.
pub fn episode_list(rows: &str) -> String {
    format!(
        r#"<table class="eplist" id="eplist"><thead><tr><th>episode</th><th>results</th><th>subtasks ok</th><th>first failed</th><th>actions</th></tr></thead><tbody>{rows}</tbody></table>"#
    )
}

/// The footer, the script and the end of the document.
pub fn tail(footer: &str) -> String {
    format!(r#"<footer class="meta">{footer}</footer><script>{JS}</script></body></html>"#)
}
