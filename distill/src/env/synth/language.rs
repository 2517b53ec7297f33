//! Templated route instructions, in three styles per path so the three differ in wording and
//! detail as R2R's three annotators do.
//!
//! Each step of a path becomes a clause naming the turn (relative to the heading the agent has
//! on arrival, or its initial heading for the first step), the room it enters and the landmark
//! object it passes; the last clause says where to stop, always naming the goal's object (which
//! is unique in its house). The styles decide how much is said:
//! - detailed: every step's object, most room changes;
//! - rooms: every step names the room it enters, or else its object;
//! - concise: turns, most room changes and objects; silent straight steps are left out.
//!
//! The concise style is the hard one, as R2R's terser annotators are: an agent must bridge the
//! steps it does not name from the turns (always said) and the features, which show objects
//! and rooms farther along a direction, not only the adjacent viewpoint.

use rand::seq::SliceRandom;
use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::catalogue::RoomKind;

/// A change of heading, as an instruction would say it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum Turn {
    Straight,
    SlightLeft,
    SlightRight,
    Left,
    Right,
    SharpLeft,
    SharpRight,
    Around,
}

impl Turn {
    /// `delta` is the change of heading in radians, wrapped to (−π, π]. Headings are measured
    /// clockwise from +y, so a positive change is a turn to the right.
    pub(crate) fn classify(delta: f64) -> Turn {
        let d = delta.to_degrees();
        let right = d > 0.0;
        match d.abs() {
            a if a <= 25.0 => Turn::Straight,
            a if a <= 65.0 => {
                if right {
                    Turn::SlightRight
                } else {
                    Turn::SlightLeft
                }
            }
            a if a <= 130.0 => {
                if right {
                    Turn::Right
                } else {
                    Turn::Left
                }
            }
            a if a <= 160.0 => {
                if right {
                    Turn::SharpRight
                } else {
                    Turn::SharpLeft
                }
            }
            _ => Turn::Around,
        }
    }

    fn phrases(self) -> &'static [&'static str] {
        match self {
            Turn::Straight => &[
                "walk forward",
                "go straight",
                "head straight",
                "walk straight ahead",
            ],
            Turn::SlightLeft => &[
                "bear left",
                "veer left",
                "turn slightly left",
                "go slightly left",
            ],
            Turn::SlightRight => &[
                "bear right",
                "veer right",
                "turn slightly right",
                "go slightly right",
            ],
            Turn::Left => &[
                "turn left",
                "make a left",
                "take a left",
                "go left",
                "turn to your left",
            ],
            Turn::Right => &[
                "turn right",
                "make a right",
                "take a right",
                "go right",
                "turn to your right",
            ],
            Turn::SharpLeft => &["make a sharp left", "turn sharply left", "take a hard left"],
            Turn::SharpRight => &[
                "make a sharp right",
                "turn sharply right",
                "take a hard right",
            ],
            Turn::Around => &["turn around", "turn back", "turn all the way around"],
        }
    }
}

/// One move along a path, from the viewpoint before it to `object`'s viewpoint.
#[derive(Clone, Debug)]
pub(crate) struct Step {
    pub turn: Turn,
    /// The room kind entered, if the move crosses into another room.
    pub entered: Option<RoomKind>,
    /// The room kind of the viewpoint reached.
    pub room: RoomKind,
    /// The landmark object of the viewpoint reached.
    pub object: &'static str,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Style {
    Detailed,
    Rooms,
    Concise,
}

const CONTINUE: &[&str] = &[
    "continue straight",
    "keep going straight",
    "go straight ahead",
    "keep walking forward",
];
const ENTER: &[&str] = &["enter", "go into", "walk into", "step into", "head into"];
const PASS: &[&str] = &[
    "walk past",
    "go past",
    "pass",
    "head to",
    "walk to",
    "continue past",
    "go toward",
    "walk toward",
];
const AND_PASS: &[&str] = &[
    "and walk past",
    "and pass",
    "and go past",
    "and head to",
    "and go toward",
];
const STOP_AT: &[&str] = &[
    "stop next to",
    "stop by",
    "wait next to",
    "stop in front of",
    "stop at",
    "wait by",
    "stop beside",
];
const GO_TO: &[&str] = &["walk to", "go to", "head to", "continue to"];
const AND_STOP: &[&str] = &["stop", "wait there", "stop there"];
const TURN_THEN: &[&str] = &[" and ", " and then ", ", "];
const CLAUSE_JOIN: &[&str] = &[", then ", " and ", ", "];

fn pick(rng: &mut ChaCha8Rng, options: &'static [&'static str]) -> &'static str {
    options.choose(rng).expect("phrase lists are not empty")
}

/// Three distinct instructions for a path of `steps` (at least one).
pub(crate) fn instructions(steps: &[Step], rng: &mut ChaCha8Rng) -> Vec<String> {
    let styles = [Style::Detailed, Style::Rooms, Style::Concise];
    let first = rng.gen_range(0..styles.len());
    let mut out: Vec<String> = Vec::with_capacity(styles.len());
    for i in 0..styles.len() {
        let style = styles[(first + i) % styles.len()];
        let mut text = describe(steps, style, rng);
        // Styles make a repeat unlikely; redraw the wording if one happens anyway.
        for _ in 0..32 {
            if !out.contains(&text) {
                break;
            }
            text = describe(steps, style, rng);
        }
        out.push(text);
    }
    out
}

fn describe(steps: &[Step], style: Style, rng: &mut ChaCha8Rng) -> String {
    let last = steps.len() - 1;
    let mut clauses: Vec<String> = Vec::with_capacity(steps.len());
    for (t, step) in steps.iter().enumerate() {
        let turn = match step.turn {
            Turn::Straight => {
                (t == 0 && rng.gen_bool(0.5)).then(|| pick(rng, Turn::Straight.phrases()))
            }
            other => Some(pick(rng, other.phrases())),
        };
        if t == last {
            clauses.push(goal_clause(step, turn, style, rng));
            continue;
        }
        let mention_room = step.entered.is_some()
            && match style {
                Style::Rooms => true,
                Style::Detailed | Style::Concise => rng.gen_bool(0.6),
            };
        let mention_object = match style {
            Style::Detailed => true,
            Style::Rooms => !mention_room,
            Style::Concise => rng.gen_bool(0.6),
        };
        let movement = match (mention_room, mention_object) {
            (true, true) => Some(format!(
                "{} the {} {} the {}",
                pick(rng, ENTER),
                step.room.name(),
                pick(rng, AND_PASS),
                step.object
            )),
            (true, false) => Some(format!("{} the {}", pick(rng, ENTER), step.room.name())),
            (false, true) => Some(format!("{} the {}", pick(rng, PASS), step.object)),
            (false, false) => None,
        };
        let clause = match (turn, movement) {
            (Some(turn), Some(movement)) => {
                Some(format!("{turn}{}{movement}", pick(rng, TURN_THEN)))
            }
            (Some(turn), None) => Some(turn.to_string()),
            (None, Some(movement)) => Some(movement),
            (None, None) => (style != Style::Concise).then(|| pick(rng, CONTINUE).to_string()),
        };
        clauses.extend(clause);
    }
    join_clauses(&clauses, rng)
}

fn goal_clause(step: &Step, turn: Option<&str>, style: Style, rng: &mut ChaCha8Rng) -> String {
    let enter = step
        .entered
        .filter(|_| style != Style::Concise || rng.gen_bool(0.6))
        .map(|room| format!("{} the {}", pick(rng, ENTER), room.name()));
    let in_room = enter.is_none() && (style == Style::Rooms || rng.gen_bool(0.3));
    let target = if in_room {
        format!("the {} in the {}", step.object, step.room.name())
    } else {
        format!("the {}", step.object)
    };
    let stop = if rng.gen_bool(0.3) {
        format!("{} {target} and {}", pick(rng, GO_TO), pick(rng, AND_STOP))
    } else {
        format!("{} {target}", pick(rng, STOP_AT))
    };
    let parts: Vec<String> = turn
        .map(str::to_string)
        .into_iter()
        .chain(enter)
        .chain([stop])
        .collect();
    match parts.len() {
        1 => parts.into_iter().next().expect("one part"),
        2 => format!("{}{}{}", parts[0], pick(rng, TURN_THEN), parts[1]),
        _ => format!("{}, {} and {}", parts[0], parts[1], parts[2]),
    }
}

/// Clauses into sentences of one or two clauses each, capitalised and full-stopped.
fn join_clauses(clauses: &[String], rng: &mut ChaCha8Rng) -> String {
    let mut text = String::new();
    let mut in_sentence = 0;
    for (i, clause) in clauses.iter().enumerate() {
        if i > 0 && in_sentence < 2 && rng.gen_bool(0.6) {
            text.push_str(pick(rng, CLAUSE_JOIN));
            text.push_str(clause);
            in_sentence += 1;
            continue;
        }
        if i > 0 {
            text.push_str(". ");
        }
        let mut chars = clause.chars();
        if let Some(c) = chars.next() {
            text.extend(c.to_uppercase());
            text.push_str(chars.as_str());
        }
        in_sentence = 1;
    }
    text.push('.');
    text
}
