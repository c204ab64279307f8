//! The greedy geodesic follower (the expert), in the spirit of habitat-sim's
//! `GreedyGeodesicFollower`: `stop` within the goal radius; otherwise turn towards the next
//! waypoint of the geodesic path (the farthest point down the distance field still in clear line
//! of sight) and move forward when facing it within half a turn. When a forward move would not
//! make progress (an obstacle), a short look-ahead over action sequences picks the first action
//! of the sequence that gets closest to the goal.

use lhvln::Action;

use crate::geodesic::DistanceField;
use crate::grid::Grid;
use crate::motion::{step, AgentState, TURN_DEG};

/// Goal radius (m): the expert stops when the geodesic distance is below it.
pub const GOAL_RADIUS: f64 = 1.0;
/// How far down the path the waypoint may lie (m).
const LOOKAHEAD: f64 = 2.0;
/// Extra clearance required along the line of sight beyond the agent radius (m).
const LOS_MARGIN: f32 = 0.05;

/// Whether the straight segment between two points stays navigable with some margin.
fn line_of_sight(g: &Grid, radius: f64, a: (f64, f64), b: (f64, f64)) -> bool {
    let len = ((b.0 - a.0).powi(2) + (b.1 - a.1).powi(2)).sqrt();
    let n = (len / (0.5 * g.res)).ceil().max(1.0) as usize;
    for s in 1..=n {
        let t = s as f64 / n as f64;
        let (x, z) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
        let Some((i, j)) = g.cell(x, z) else {
            return false;
        };
        let k = g.idx(i, j);
        if !g.nav[k] {
            return false;
        }
        if t * len > 0.3 && g.clearance[k] < radius as f32 + LOS_MARGIN {
            return false;
        }
    }
    true
}

/// The next waypoint towards the field's sources from `(x, z)`.
pub fn waypoint(
    g: &Grid,
    field: &DistanceField,
    radius: f64,
    x: f64,
    z: f64,
) -> Option<(f64, f64)> {
    let (i, j) = g.cell(x, z)?;
    let mut k = g.idx(i, j);
    let mut travelled = 0.0;
    let mut best = None;
    let mut prev = g.center_of(k);
    while let Some(nk) = field.descend(g, k) {
        let c = g.center_of(nk);
        travelled += ((c.0 - prev.0).powi(2) + (c.1 - prev.1).powi(2)).sqrt();
        prev = c;
        k = nk;
        if best.is_none() || line_of_sight(g, radius, (x, z), c) {
            best = Some(c);
        } else {
            break;
        }
        if travelled > LOOKAHEAD || field.dist[k] == 0.0 {
            break;
        }
    }
    best
}

/// Signed angle in degrees from heading `yaw` to the direction `(dx, dz)`, in (-180, 180].
pub(crate) fn relative_angle(yaw: i32, dx: f64, dz: f64) -> f64 {
    // forward_dir(theta) = (-sin theta, -cos theta)  =>  theta = atan2(-dx, -dz).
    let want = (-dx).atan2(-dz).to_degrees();
    let have = (yaw - 180) as f64;
    let mut d = (want - have).rem_euclid(360.0);
    if d > 180.0 {
        d -= 360.0;
    }
    d
}

/// The turn that brings `(x, z)` within half a turn of the heading, or `None` when it is.
fn turn_towards(s: AgentState, x: f64, z: f64) -> Option<Action> {
    let ang = relative_angle(s.yaw, x - s.x, z - s.z);
    let half = TURN_DEG as f64 / 2.0 + 1e-6;
    if ang > half {
        Some(Action::TurnLeft)
    } else if ang < -half {
        Some(Action::TurnRight)
    } else {
        None
    }
}

/// How the expert ends a subtask.
#[derive(Debug, Clone, PartialEq)]
pub struct Finish {
    /// The expert stops once the geodesic distance is below this (m).
    pub radius: f64,
    /// Centres of the target's instances. When not empty, the expert first turns (in place) to
    /// face the nearest one within half a turn, so the target is in the front view at `stop`.
    pub face: Vec<(f64, f64)>,
}

/// The expert's next action at state `s` for the target of `field`, ending as `finish` says.
pub fn next_action(
    g: &Grid,
    field: &DistanceField,
    radius: f64,
    s: AgentState,
    finish: &Finish,
) -> Action {
    let d0 = field.at(g, s.x, s.z);
    if d0 < finish.radius {
        let nearest = finish.face.iter().min_by(|a, b| {
            let da = (a.0 - s.x).powi(2) + (a.1 - s.z).powi(2);
            let db = (b.0 - s.x).powi(2) + (b.1 - s.z).powi(2);
            da.total_cmp(&db)
        });
        if let Some(turn) = nearest.and_then(|&(cx, cz)| turn_towards(s, cx, cz)) {
            return turn;
        }
        return Action::Stop;
    }
    if !d0.is_finite() {
        return Action::Stop;
    }
    if let Some((wx, wz)) = waypoint(g, field, radius, s.x, s.z) {
        if let Some(turn) = turn_towards(s, wx, wz) {
            return turn;
        }
        let f = step(g, s, Action::MoveForward).state;
        if field.at(g, f.x, f.z) < d0 - 0.02 {
            return Action::MoveForward;
        }
    }
    search(g, field, s, d0)
}

/// Depth-limited search over turn/forward sequences; returns the first action of the best one.
fn search(g: &Grid, field: &DistanceField, s: AgentState, d0: f64) -> Action {
    let mut best = (f64::INFINITY, usize::MAX, Action::TurnLeft);
    // Sequences of up to 6 turns in one direction followed by up to 2 forwards.
    for (ti, turn) in [Action::TurnLeft, Action::TurnRight]
        .into_iter()
        .enumerate()
    {
        let mut t = s;
        for nturn in 0..=6usize {
            if nturn > 0 {
                t = step(g, t, turn).state;
            }
            let mut f = t;
            for nf in 1..=2usize {
                f = step(g, f, Action::MoveForward).state;
                let d = field.at(g, f.x, f.z);
                let cost = nturn + nf;
                if d < d0 - 0.02 && (d + 0.05 * cost as f64) < best.0 {
                    let first = if nturn == 0 {
                        Action::MoveForward
                    } else {
                        turn
                    };
                    best = (d + 0.05 * cost as f64, cost * 2 + ti, first);
                }
            }
        }
    }
    best.2
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn relative_angles() {
        // Facing -Z (yaw 180); a point at -X is 90 degrees to the left.
        assert!((relative_angle(180, -1.0, 0.0) - 90.0).abs() < 1e-9);
        assert!((relative_angle(180, 1.0, 0.0) + 90.0).abs() < 1e-9);
        assert!(relative_angle(180, 0.0, -1.0).abs() < 1e-9);
        assert!((relative_angle(0, 0.0, -1.0).abs() - 180.0).abs() < 1e-9);
    }
}
