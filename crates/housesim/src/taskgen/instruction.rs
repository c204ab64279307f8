//! The instructions in the LH-VLN style: a carrying task's text and subtask list (with
//! `Grab`/`Release` between the moves), a visiting task's, and the step-by-step text of one
//! segment from its actions and the rooms passed.

use lhvln::format::format_move_to;
use lhvln::Action;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::TaskTarget;
use crate::catalog::{physique, Placement};

fn room_phrase(label: &str) -> String {
    label.to_lowercase()
}

fn pick<'a>(rng: &mut ChaCha8Rng, xs: &'a [&'a str]) -> &'a str {
    xs[rng.random_range(0..xs.len())]
}

/// The clause for carrying `a` to `b`.
fn carry_clause(rng: &mut ChaCha8Rng, a: &TaskTarget, b: &TaskTarget) -> String {
    let (ca, ra, cb, rb) = (
        &a.category,
        room_phrase(&a.room),
        &b.category,
        room_phrase(&b.room),
    );
    let surface = physique(cb).placement != Placement::Hanging && physique(cb).height < 1.3;
    let put = if surface {
        "place it on"
    } else {
        "leave it by"
    };
    match rng.random_range(0..7) {
        0 => format!("bring the {ca} from the {ra} to the {cb} in the {rb}"),
        1 => format!("take the {ca} in the {ra} to the {cb} in the {rb}"),
        2 => format!("get the {ca} in the {ra} and {put} the {cb} in the {rb}"),
        3 => format!("pick up the {ca} in the {ra}, then put it next to the {cb} in the {rb}"),
        4 => format!("go to the {ra} to fetch the {ca} and deliver it to the {cb} in the {rb}"),
        5 => format!("find the {ca} in the {ra} and carry it to the {cb} in the {rb}"),
        _ => format!("move the {ca} from the {ra} over to the {cb} in the {rb}"),
    }
}

fn capitalise(s: &str) -> String {
    let mut c = s.chars();
    match c.next() {
        Some(f) => f.to_uppercase().collect::<String>() + c.as_str(),
        None => String::new(),
    }
}

/// The instruction and subtask list for the targets (2, 3 or 4).
pub fn instruction(rng: &mut ChaCha8Rng, t: &[TaskTarget]) -> (String, Vec<String>) {
    let mv = |x: &TaskTarget| format_move_to(&x.category, &x.region.to_string());
    let grab = |x: &TaskTarget| format!("Grab('{}')", x.category);
    let release = |x: &TaskTarget| format!("Release('{}')", x.category);
    let first = carry_clause(rng, &t[0], &t[1]);
    let mut subtasks = vec![mv(&t[0]), grab(&t[0]), mv(&t[1]), release(&t[0])];
    let text = match t.len() {
        2 => first,
        3 => {
            let (c, r) = (&t[2].category, room_phrase(&t[2].room));
            subtasks.push(mv(&t[2]));
            let tail = match rng.random_range(0..4) {
                0 => format!(", then go to the {c} in the {r}"),
                1 => format!(", and finally check the {c} in the {r}"),
                2 => format!(", after that wait by the {c} in the {r}"),
                _ => format!(", then head to the {c} in the {r}"),
            };
            first + &tail
        }
        _ => {
            let second = carry_clause(rng, &t[2], &t[3]);
            subtasks.extend([mv(&t[2]), grab(&t[2]), mv(&t[3]), release(&t[2])]);
            let glue = pick(rng, &[", then ", ", and afterwards ", "; next, "]);
            first + glue + &second
        }
    };
    (capitalise(&text), subtasks)
}

/// The instruction and subtask list of a visiting task (no carrying): one `Move_to` per target,
/// for houses whose targets are large furniture ([`crate::house::TaskRules::small_carried`] off).
pub fn visit_instruction(rng: &mut ChaCha8Rng, t: &[TaskTarget]) -> (String, Vec<String>) {
    let subtasks = t
        .iter()
        .map(|x| format_move_to(&x.category, &x.region.to_string()))
        .collect();
    let place = |x: &TaskTarget| format!("the {} in the {}", x.category, room_phrase(&x.room));
    let mut text = match rng.random_range(0..3) {
        0 => format!("go to {}", place(&t[0])),
        1 => format!("walk to {}", place(&t[0])),
        _ => format!("find {}", place(&t[0])),
    };
    for (i, x) in t.iter().enumerate().skip(1) {
        let glue = if i + 1 == t.len() && t.len() > 2 {
            ", and finally "
        } else {
            pick(rng, &[", then ", ", after that "])
        };
        text.push_str(glue);
        text.push_str(&format!(
            "{} {}",
            pick(rng, &["go to", "visit", "find"]),
            place(x)
        ));
    }
    (capitalise(&text), subtasks)
}

/// A step-by-step instruction for one segment, from its actions and the rooms passed
/// ("Turn left, walk through the hall into the kitchen, and finally go straight to the sink.").
pub fn step_instruction(
    rng: &mut ChaCha8Rng,
    actions: &[Action],
    rooms: &[String],
    target: &str,
) -> String {
    // Runs of equal actions with the room at the run's end.
    let mut runs: Vec<(Action, usize, String, String)> = Vec::new();
    for (i, &a) in actions.iter().enumerate() {
        if a == Action::Stop {
            continue;
        }
        let room = rooms.get(i).cloned().unwrap_or_default();
        let before = if i > 0 {
            rooms.get(i - 1).cloned().unwrap_or_default()
        } else {
            room.clone()
        };
        match runs.last_mut() {
            Some(r) if r.0 == a => {
                r.1 += 1;
                r.3 = room;
            }
            _ => runs.push((a, 1, before, room)),
        }
    }
    let mut parts: Vec<String> = Vec::new();
    let last_fwd = runs.iter().rposition(|r| r.0 == Action::MoveForward);
    for (i, (a, n, from, to)) in runs.iter().enumerate() {
        let dir = if *a == Action::TurnLeft {
            "left"
        } else {
            "right"
        };
        let p = match a {
            Action::TurnLeft | Action::TurnRight => match n {
                1 => format!("turn slightly {dir}"),
                2 | 3 => format!("turn {dir}"),
                4 | 5 => format!("turn sharply {dir}"),
                _ => "turn around".to_string(),
            },
            _ => {
                if Some(i) == last_fwd {
                    continue;
                }
                if from != to && !to.is_empty() {
                    let (f, t) = (room_phrase(from), room_phrase(to));
                    match rng.random_range(0..3) {
                        0 => format!("walk through the {f} into the {t}"),
                        1 => format!("leave the {f} and enter the {t}"),
                        _ => format!("go forward into the {t}"),
                    }
                } else if *n <= 2 {
                    continue;
                } else {
                    let m = *n as f64 * 0.25;
                    let here = room_phrase(to);
                    match rng.random_range(0..3) {
                        0 => format!("move forward about {m:.0} meters"),
                        1 => format!("walk straight across the {here}"),
                        _ => format!("go straight ahead through the {here}"),
                    }
                }
            }
        };
        parts.push(p);
    }
    // Keep it readable: at most 5 steps before the final approach.
    if parts.len() > 5 {
        let keep_tail = parts.split_off(parts.len() - 3);
        parts.truncate(2);
        parts.extend(keep_tail);
    }
    let fin = pick(
        rng,
        &[
            "finally go straight to the",
            "and finally walk up to the",
            "then stop next to the",
        ],
    );
    let mut s = parts.join(", ");
    if s.is_empty() {
        s = format!("go straight to the {target}");
    } else {
        s = format!("{s}, {fin} {target}");
    }
    capitalise(&s) + "."
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn step_instructions_read_naturally() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let a = [
            Action::TurnLeft,
            Action::TurnLeft,
            Action::MoveForward,
            Action::MoveForward,
            Action::MoveForward,
            Action::MoveForward,
            Action::TurnRight,
            Action::MoveForward,
            Action::Stop,
        ];
        let rooms: Vec<String> = [
            "Hall", "Hall", "Hall", "Hall", "Kitchen", "Kitchen", "Kitchen", "Kitchen", "Kitchen",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        let s = step_instruction(&mut rng, &a, &rooms, "sink");
        assert!(s.starts_with("Turn left"), "{s}");
        assert!(s.contains("kitchen") && s.ends_with("sink."), "{s}");
    }
}
