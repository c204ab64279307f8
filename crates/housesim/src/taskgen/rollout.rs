//! The expert's recorded trajectory: the expert run from the start through every target, one
//! `trial_k` per subtask, within the official step cap.

use anyhow::bail;
use lhvln::format::Trial;
use lhvln::Action;

use super::MAX_EXPERT_STEPS;
use crate::expert;
use crate::motion::{step, AgentState};
use crate::world::World;

type Rollout = (Vec<Trial>, Vec<AgentState>, Vec<usize>, Vec<f64>);

/// Runs the expert from `start` through every target; each trial must contain at least one move.
pub fn rollout(
    world: &World,
    fields: &[std::sync::Arc<crate::geodesic::DistanceField>],
    finishes: &[expert::Finish],
    start: AgentState,
) -> anyhow::Result<Rollout> {
    let g = &world.house.grid;
    let radius = world.house.params.agent_radius;
    let mut trials = Vec::new();
    let mut states = vec![start];
    let mut stages = vec![0];
    let mut geo = Vec::new();
    let mut cur = start;
    let mut moves = 0usize;
    let rec = |s: &AgentState| -> ([f64; 3], i32) { ([s.x, 0.0, s.z], s.yaw) };
    for (j, f) in fields.iter().enumerate() {
        let mut t = Trial {
            pos: Vec::new(),
            yaw: Vec::new(),
            action: Vec::new(),
        };
        if j == 0 {
            let (p, y) = rec(&start);
            t.pos.push(p);
            t.yaw.push(y);
            t.action.push(Action::Stop);
        }
        let d0 = f.at(g, cur.x, cur.z);
        if !d0.is_finite() {
            bail!("target {j} unreachable");
        }
        geo.push(d0);
        let mut m = 0;
        loop {
            let a = expert::next_action(g, f, radius, cur, &finishes[j]);
            if a == Action::Stop {
                if f.at(g, cur.x, cur.z) >= finishes[j].radius {
                    bail!("expert gave up on target {j}");
                }
                let (p, y) = rec(&cur);
                t.pos.push(p);
                t.yaw.push(y);
                t.action.push(Action::Stop);
                states.push(cur);
                stages.push(j);
                break;
            }
            cur = step(g, cur, a).state;
            m += 1;
            moves += 1;
            if moves > MAX_EXPERT_STEPS {
                bail!("expert exceeded {MAX_EXPERT_STEPS} steps");
            }
            let (p, y) = rec(&cur);
            t.pos.push(p);
            t.yaw.push(y);
            t.action.push(a);
            states.push(cur);
            stages.push(j);
        }
        if m == 0 {
            bail!("target {j} needs no move");
        }
        trials.push(t);
    }
    Ok((trials, states, stages, geo))
}
