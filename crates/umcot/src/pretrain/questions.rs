//! The perception questions of one pose and their reference answers: the description of the
//! views, "where is" in the short or the mission form, and the navigation step.

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::{ExpertChunk, LocateForm, ViewSample, VIEWS_LINE};

/// The three view names, in [`ViewSample::views`] order.
const SIDES: [&str; 3] = ["left", "front", "right"];

/// Which question a [`Question`] asks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Kind {
    /// "What do you see?"
    Describe,
    /// "Where is the X?"
    Locate,
    /// The navigation prompt, answered with actions ([`LocateForm::Act`]).
    Act,
}

/// One question about a sample's views with its reference answer.
#[derive(Debug, Clone, PartialEq)]
pub struct Question {
    /// Which kind.
    pub kind: Kind,
    /// The user text (with the three `<image>` placeholders).
    pub prompt: String,
    /// The answer.
    pub answer: String,
}

/// A distance to the nearest half metre, as written in answers (`1.5 m`).
fn metres(d: f32) -> String {
    format!("{:.1} m", (d * 2.0).round() / 2.0)
}

/// The questions of a sample: a description, and where one category is (half the time one the
/// views show, otherwise any of `categories`), put in `form`. [`LocateForm::Act`] asks about a
/// category the expert can reach (half the time one the views show) and answers with the
/// expert's actions; a sample without expert chunks gets the description alone.
pub fn questions(
    s: &ViewSample,
    categories: &[String],
    form: LocateForm,
    rng: &mut ChaCha8Rng,
) -> Vec<Question> {
    if form == LocateForm::Mix {
        let of_kind = |form, kind, rng: &mut ChaCha8Rng| {
            questions(s, categories, form, rng)
                .into_iter()
                .filter(move |q| q.kind == kind)
        };
        let mut out = questions(s, categories, LocateForm::Short, rng);
        out.extend(of_kind(LocateForm::Mission, Kind::Locate, rng));
        out.extend(of_kind(LocateForm::Act, Kind::Act, rng));
        return out;
    }
    let describe = SIDES
        .iter()
        .zip(&s.seen)
        .map(|(side, seen)| {
            let what = if seen.is_empty() {
                "nothing".to_string()
            } else {
                seen.iter()
                    .map(|o| format!("{} {}", o.category, metres(o.distance)))
                    .collect::<Vec<_>>()
                    .join(", ")
            };
            format!("{side}: {what}.")
        })
        .collect::<Vec<_>>()
        .join(" ");
    let visible: Vec<&str> = s
        .seen
        .iter()
        .flatten()
        .map(|o| o.category.as_str())
        .collect();
    let describe = Question {
        kind: Kind::Describe,
        prompt: format!("{VIEWS_LINE}\nWhat do you see?"),
        answer: describe,
    };
    if form == LocateForm::Act {
        return match act_question(s, &visible, categories, rng) {
            Some(q) => vec![describe, q],
            None => vec![describe],
        };
    }
    let target = if !visible.is_empty() && (categories.is_empty() || rng.random_bool(0.5)) {
        visible[rng.random_range(0..visible.len())].to_string()
    } else if categories.is_empty() {
        String::new()
    } else {
        categories[rng.random_range(0..categories.len())].clone()
    };
    // The view that shows the target most (the nearest distance over views).
    let best = (0..3)
        .filter_map(|k| {
            s.seen[k]
                .iter()
                .find(|o| o.category == target)
                .map(|o| (k, o.pixels))
        })
        .max_by_key(|&(_, px)| px);
    let locate = match best {
        Some((k, _)) => {
            let d = s
                .seen
                .iter()
                .flatten()
                .filter(|o| o.category == target)
                .map(|o| o.distance)
                .fold(f32::INFINITY, f32::min);
            format!("{}, {}.", SIDES[k], metres(d))
        }
        None => "not in view.".to_string(),
    };
    vec![
        describe,
        Question {
            kind: Kind::Locate,
            prompt: locate_prompt(&target, categories, form, rng),
            answer: locate,
        },
    ]
}

/// The [`LocateForm::Act`] question of a sample: the mission prompt about a category the
/// expert reaches (half the time one of `visible`), answered with its chunk.
fn act_question(
    s: &ViewSample,
    visible: &[&str],
    categories: &[String],
    rng: &mut ChaCha8Rng,
) -> Option<Question> {
    if s.expert.is_empty() {
        return None;
    }
    let seen: Vec<&ExpertChunk> = s
        .expert
        .iter()
        .filter(|c| visible.contains(&c.category.as_str()))
        .collect();
    let chunk = if !seen.is_empty() && rng.random_bool(0.5) {
        seen[rng.random_range(0..seen.len())]
    } else {
        &s.expert[rng.random_range(0..s.expert.len())]
    };
    let answer = crate::prompt::build_answer(crate::Mode::NonCot, None, None, &chunk.actions)
        .expect("a non-CoT answer needs no reasoning");
    Some(Question {
        kind: Kind::Act,
        prompt: locate_prompt(&chunk.category, categories, LocateForm::Mission, rng),
        answer,
    })
}

/// The "where is `target`" prompt in `form` (the draws of `mission` come after every draw of
/// the short form, so short-form runs ask what they always asked).
fn locate_prompt(
    target: &str,
    categories: &[String],
    form: LocateForm,
    rng: &mut ChaCha8Rng,
) -> String {
    match form {
        LocateForm::Short => format!("{VIEWS_LINE}\nWhere is the {target}?"),
        LocateForm::Mission | LocateForm::Act | LocateForm::Mix => {
            let others: Vec<&String> = categories.iter().filter(|c| *c != target).collect();
            let other = match others.len() {
                0 => target,
                n => others[rng.random_range(0..n)].as_str(),
            };
            let stop_count = usize::from(rng.random_bool(0.5));
            let (a, b) = if stop_count == 0 {
                (target, other)
            } else {
                (other, target)
            };
            let instruction =
                format!("Find the {a} in the living room, then go to the {b} in the living room");
            crate::prompt::build_user_prompt(
                crate::Mode::NonCot,
                &crate::prompt::PromptInput {
                    instruction: &instruction,
                    history_count: 0,
                    stop_count,
                    window_size: crate::prompt::WINDOW_SIZE,
                },
            )
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::Seen;
    use super::*;
    use lhvln::Action;
    use rand::SeedableRng;

    fn seen(category: &str, pixels: u32, distance: f32) -> Seen {
        Seen {
            category: category.into(),
            pixels,
            distance,
        }
    }

    /// The answers say what each view shows, and where the asked object is seen most.
    #[test]
    fn answers_describe_the_views_and_locate_the_target() {
        let s = ViewSample {
            views: Default::default(),
            seen: [
                vec![seen("bed", 300, 2.26), seen("plant", 40, 3.1)],
                vec![seen("bed", 900, 1.9)],
                vec![],
            ],
            expert: vec![],
        };
        let cats = vec!["couch".to_string()];
        let mut asked_bed = false;
        let mut asked_couch = false;
        for seed in 0..40 {
            let [d, l]: [Question; 2] = questions(
                &s,
                &cats,
                LocateForm::Short,
                &mut ChaCha8Rng::seed_from_u64(seed),
            )
            .try_into()
            .unwrap();
            assert_eq!(
                d.answer,
                "left: bed 2.5 m, plant 3.0 m. front: bed 2.0 m. right: nothing."
            );
            assert!(d.prompt.starts_with(VIEWS_LINE) && d.prompt.ends_with("What do you see?"));
            match l.prompt.rsplit("Where is the ").next().unwrap() {
                "bed?" => {
                    asked_bed = true;
                    assert_eq!(l.answer, "front, 2.0 m.");
                }
                "plant?" => assert_eq!(l.answer, "left, 3.0 m."),
                "couch?" => {
                    asked_couch = true;
                    assert_eq!(l.answer, "not in view.");
                }
                other => panic!("unexpected question {other:?}"),
            }
        }
        assert!(asked_bed && asked_couch);
    }

    /// The mission form asks about the mission's current target (the first before any stop,
    /// the second after one) inside the navigation prompt, with the short form's answers, and
    /// draws the short form's questions unchanged.
    #[test]
    fn mission_questions_ask_for_the_current_target_in_the_navigation_prompt() {
        let s = ViewSample {
            views: Default::default(),
            seen: [
                vec![seen("bed", 300, 2.26)],
                vec![],
                vec![seen("plant", 90, 1.2)],
            ],
            expert: vec![],
        };
        let cats = vec!["bed".to_string(), "couch".to_string(), "plant".to_string()];
        let mut stops = [false; 2];
        for seed in 0..40 {
            let rng = || ChaCha8Rng::seed_from_u64(seed);
            let [_, short]: [Question; 2] = questions(&s, &cats, LocateForm::Short, &mut rng())
                .try_into()
                .unwrap();
            let [_, l]: [Question; 2] = questions(&s, &cats, LocateForm::Mission, &mut rng())
                .try_into()
                .unwrap();
            assert_eq!(l.answer, short.answer, "seed {seed}");
            let target = short.prompt.rsplit("Where is the ").next().unwrap();
            let target = target.trim_end_matches('?');
            let mission = l.prompt.split("# Your mission is: ").nth(1).unwrap();
            let mission = mission.lines().next().unwrap();
            let stop_count = if l.prompt.contains("<|stop|> 1 times") {
                1
            } else {
                0
            };
            stops[stop_count] = true;
            let current = mission
                .split(", then go to the ")
                .nth(stop_count)
                .unwrap()
                .trim_start_matches("Find the ");
            assert!(
                current.starts_with(&format!("{target} in the living room")),
                "seed {seed}: {mission}"
            );
            assert!(
                l.prompt.contains(VIEWS_LINE) && l.prompt.ends_with("<|NAV|>"),
                "seed {seed}"
            );
        }
        assert_eq!(stops, [true, true]);
    }

    /// The act form asks the mission prompt about a category the expert reaches and answers
    /// with that category's chunk, as a non-CoT sample's answer; no chunks, no question.
    #[test]
    fn act_questions_answer_the_mission_prompt_with_the_expert_chunk() {
        let chunk = |category: &str, actions: Vec<Action>| ExpertChunk {
            category: category.into(),
            actions,
        };
        let mut s = ViewSample {
            views: Default::default(),
            seen: [vec![seen("bed", 300, 2.26)], vec![], vec![]],
            expert: vec![
                chunk(
                    "bed",
                    vec![Action::TurnLeft, Action::TurnLeft, Action::Stop],
                ),
                chunk("plant", vec![Action::MoveForward; 5]),
            ],
        };
        let cats = vec!["bed".to_string(), "couch".to_string(), "plant".to_string()];
        let mut asked = [false; 2];
        for seed in 0..40 {
            let qs = questions(
                &s,
                &cats,
                LocateForm::Act,
                &mut ChaCha8Rng::seed_from_u64(seed),
            );
            let [_, q]: [Question; 2] = qs.try_into().unwrap();
            assert_eq!(q.kind, Kind::Act);
            let mission = q.prompt.split("# Your mission is: ").nth(1).unwrap();
            let mission = mission.lines().next().unwrap();
            let stop_count = usize::from(q.prompt.contains("<|stop|> 1 times"));
            let current = mission
                .split(", then go to the ")
                .nth(stop_count)
                .unwrap()
                .trim_start_matches("Find the ");
            let (k, expected) = if current.starts_with("bed ") {
                (
                    0,
                    "<think></think><var></var><answer><|left|><|left|><|stop|></answer>",
                )
            } else {
                assert!(current.starts_with("plant "), "seed {seed}: {mission}");
                (1, "<think></think><var></var><answer><|forward|><|forward|><|forward|><|forward|><|forward|></answer>")
            };
            asked[k] = true;
            assert_eq!(q.answer, expected, "seed {seed}");
        }
        assert_eq!(asked, [true, true]);
        s.expert.clear();
        let qs = questions(
            &s,
            &cats,
            LocateForm::Act,
            &mut ChaCha8Rng::seed_from_u64(0),
        );
        assert_eq!(qs.len(), 1);
        assert_eq!(qs[0].kind, Kind::Describe);
    }

    /// The mix form asks every question of a pose: the description, "where is" after the views
    /// and inside the mission, and the navigation step.
    #[test]
    fn mix_questions_ask_every_form() {
        let s = ViewSample {
            views: Default::default(),
            seen: [vec![seen("bed", 300, 2.26)], vec![], vec![]],
            expert: vec![ExpertChunk {
                category: "bed".into(),
                actions: vec![Action::TurnLeft, Action::Stop],
            }],
        };
        let cats = vec!["bed".to_string(), "couch".to_string()];
        let qs = questions(
            &s,
            &cats,
            LocateForm::Mix,
            &mut ChaCha8Rng::seed_from_u64(5),
        );
        let kinds: Vec<Kind> = qs.iter().map(|q| q.kind).collect();
        assert_eq!(
            kinds,
            [Kind::Describe, Kind::Locate, Kind::Locate, Kind::Act]
        );
        assert!(qs[1].prompt.ends_with("?") && qs[1].prompt.starts_with(VIEWS_LINE));
        assert!(qs[2].prompt.contains("# Your mission is: "));
        assert!(qs[3].prompt.contains("# Your mission is: "));
        assert_eq!(
            "mix".parse::<LocateForm>().unwrap(),
            LocateForm::Mix,
            "the CLI spelling"
        );
    }
}
