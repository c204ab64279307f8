//! Perception samples: random poses in generated houses, their three views, and what each view
//! shows (object category, visible pixels, nearest visible distance).
//!
//! They are the data of the tiny base's domain pretraining (`fantasyvln pretrain`), the
//! simulator's counterpart of the captioning and grounding data a real VLM is pretrained on.
//! Each pose also carries the expert's first actions towards every target category of its house
//! ([`ExpertChunk`]), for pretraining questions that are answered with actions; drawing them
//! takes nothing from the pose generator, so the poses and views do not depend on them. Half of
//! the poses stand within 2 m of an object and face it, so that close views (where a navigator
//! must stop) are not rare.

use image::RgbImage;
use lhvln::{Action, Robot};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::expert;
use crate::house::{House, HouseParams, Preset};
use crate::motion::{step, AgentState, TURN_DEG};
use crate::render::Visibility;
use crate::world::World;

/// One object a view shows.
#[derive(Debug, Clone, PartialEq)]
pub struct Seen {
    /// Its category (`House::objects[i].category`).
    pub category: String,
    /// Pixels it covers in the view.
    pub pixels: u32,
    /// Nearest visible distance (m).
    pub distance: f32,
}

/// The three views at one pose and what each shows.
#[derive(Debug, Clone)]
pub struct PerceptionSample {
    /// The seed of the house (see [`perception_house_seed`]).
    pub house_seed: u64,
    /// The pose.
    pub state: AgentState,
    /// Left, front, right views.
    pub views: [RgbImage; 3],
    /// Per view, the objects covering at least [`PerceptionPlan::min_fraction`] of it, most
    /// pixels first.
    pub seen: [Vec<Seen>; 3],
    /// The expert's first actions from this pose towards each reachable category of the house,
    /// in category order.
    pub expert: Vec<ExpertChunk>,
}

/// The expert's first actions from a pose towards one target category.
#[derive(Debug, Clone, PartialEq)]
pub struct ExpertChunk {
    /// The target category.
    pub category: String,
    /// Up to [`CHUNK`] actions of the greedy geodesic follower ([`expert::next_action`]),
    /// ending at its first `stop`: what a navigation sample's answer holds.
    pub actions: Vec<Action>,
}

/// Actions in an [`ExpertChunk`]: the navigation samples' window (the official `window_size`).
pub const CHUNK: usize = 5;

/// The expert's chunk from `start` towards every reachable category of `world` (the nearest
/// instance, over rooms, by geodesic distance), sorted by category.
fn expert_chunks(world: &World, start: AgentState) -> Vec<ExpertChunk> {
    let g = &world.house.grid;
    let radius = world.house.params.agent_radius;
    let mut targets: Vec<(String, String)> = world
        .house
        .objects
        .iter()
        .filter(|o| o.snap.is_some())
        .map(|o| (o.category.clone(), o.room.to_string()))
        .collect();
    targets.sort();
    targets.dedup();
    let mut best: Vec<(String, f64, Vec<Action>)> = Vec::new();
    for (category, region) in targets {
        let (Ok(field), Ok(finish)) = (
            world.field(&category, &region),
            world.finish(&category, &region),
        ) else {
            continue;
        };
        let d0 = field.at(g, start.x, start.z);
        if !d0.is_finite() {
            continue;
        }
        let mut cur = start;
        let mut actions = Vec::with_capacity(CHUNK);
        while actions.len() < CHUNK {
            let a = expert::next_action(g, &field, radius, cur, &finish);
            actions.push(a);
            if a == Action::Stop {
                break;
            }
            cur = step(g, cur, a).state;
        }
        match best.iter_mut().find(|b| b.0 == category) {
            Some(b) if d0 < b.1 => *b = (category, d0, actions),
            Some(_) => {}
            None => best.push((category, d0, actions)),
        }
    }
    best.into_iter()
        .map(|(category, _, actions)| ExpertChunk { category, actions })
        .collect()
}

/// Which houses and poses to draw.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PerceptionPlan {
    /// House preset.
    pub preset: Preset,
    /// Seed of the house seeds and poses.
    pub seed: u64,
    /// Houses.
    pub houses: usize,
    /// Poses per house.
    pub poses_per_house: usize,
    /// View side in pixels.
    pub size: u32,
    /// Smallest share of a view's pixels for an object to count as seen.
    pub min_fraction: f64,
}

impl Default for PerceptionPlan {
    fn default() -> Self {
        PerceptionPlan {
            preset: Preset::Arena,
            seed: 0,
            houses: 200,
            poses_per_house: 40,
            size: 112,
            min_fraction: 0.005,
        }
    }
}

/// The seed of perception house `i`: its own namespace, so pretraining houses are not the
/// houses of a `sim gen` dataset (those hash a scene id under the generator's name).
pub fn perception_house_seed(preset: Preset, seed: u64, i: usize) -> u64 {
    lhvln::fnv1a(&format!(
        "fantasyvln-perception/{}/{seed}/{i}",
        preset.name()
    ))
}

/// Draws the plan's samples (houses in parallel; the result depends only on the plan), house by
/// house in order.
pub fn perception_samples(plan: &PerceptionPlan) -> Vec<PerceptionSample> {
    (0..plan.houses)
        .into_par_iter()
        .flat_map_iter(|i| house_samples(plan, perception_house_seed(plan.preset, plan.seed, i)))
        .collect()
}

fn house_samples(plan: &PerceptionPlan, house_seed: u64) -> Vec<PerceptionSample> {
    let world = World::new(House::generate(
        HouseParams::preset(plan.preset),
        house_seed,
    ));
    let g = &world.house.grid;
    let nav: Vec<usize> = (0..g.nav.len()).filter(|&k| g.nav[k]).collect();
    if nav.is_empty() {
        return Vec::new();
    }
    let objects = &world.house.objects;
    let mut rng = ChaCha8Rng::seed_from_u64(house_seed ^ 0x7065_7263_6570_7431);
    let min_pixels = (plan.min_fraction * (plan.size * plan.size) as f64).ceil() as u32;
    (0..plan.poses_per_house)
        .map(|p| {
            let state = if p % 2 == 1 && !objects.is_empty() {
                near_pose(&world, &nav, &mut rng)
            } else {
                let (x, z) = g.center_of(nav[rng.random_range(0..nav.len())]);
                AgentState {
                    x,
                    z,
                    yaw: random_yaw(&mut rng),
                }
            };
            let robot = if rng.random_bool(0.5) {
                Robot::Spot
            } else {
                Robot::Stretch
            };
            let mut vis: [Visibility; 3] = Default::default();
            let v = world.views(&state, robot, plan.size, Some(&mut vis));
            let seen = vis.map(|vis| {
                let mut s: Vec<Seen> = (0..objects.len())
                    .filter(|&i| vis.object_pixels[i] >= min_pixels.max(1))
                    .map(|i| Seen {
                        category: objects[i].category.clone(),
                        pixels: vis.object_pixels[i],
                        distance: vis.object_distance[i],
                    })
                    .collect();
                s.sort_by_key(|o| std::cmp::Reverse(o.pixels));
                s
            });
            PerceptionSample {
                house_seed,
                state,
                views: [v.left, v.front, v.right],
                seen,
                expert: expert_chunks(&world, state),
            }
        })
        .collect()
}

/// A yaw on the agent's 30-degree lattice, in (-180, 180].
fn random_yaw(rng: &mut ChaCha8Rng) -> i32 {
    let k = rng.random_range(0..360 / TURN_DEG);
    180 - k * TURN_DEG
}

/// A navigable cell within 2 m of a random object, facing it to the nearest lattice yaw (give
/// or take one turn).
fn near_pose(world: &World, nav: &[usize], rng: &mut ChaCha8Rng) -> AgentState {
    let g = &world.house.grid;
    let o = &world.house.objects[rng.random_range(0..world.house.objects.len())];
    let close: Vec<usize> = nav
        .iter()
        .copied()
        .filter(|&k| {
            let (x, z) = g.center_of(k);
            o.footprint_distance(x, z) < 2.0
        })
        .collect();
    let pool = if close.is_empty() { nav } else { &close };
    let (x, z) = g.center_of(pool[rng.random_range(0..pool.len())]);
    let (cx, cz) = o.foot.center();
    // Heading theta faces (-sin theta, -cos theta); yaw = degrees(theta) + 180.
    let theta = (-(cx - x)).atan2(-(cz - z));
    let yaw = theta.to_degrees() + 180.0;
    let lattice = (yaw / TURN_DEG as f64).round() as i32 + rng.random_range(-1..=1);
    AgentState {
        x,
        z,
        yaw: lhvln::Pose::wrap_yaw(lattice * TURN_DEG),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The samples are a pure function of the plan; facing poses see their object in front.
    #[test]
    fn samples_are_deterministic_and_see_the_arena_furniture() {
        let plan = PerceptionPlan {
            houses: 3,
            poses_per_house: 8,
            size: 64,
            ..PerceptionPlan::default()
        };
        let a = perception_samples(&plan);
        let b = perception_samples(&plan);
        assert_eq!(a.len(), 24);
        for (x, y) in a.iter().zip(&b) {
            assert_eq!(x.state, y.state);
            assert_eq!(x.seen, y.seen);
            assert_eq!(x.views[1], y.views[1]);
            assert_eq!(x.expert, y.expert);
        }
        let palette = crate::house::ARENA_FURNITURE;
        let mut front_hits = 0;
        for s in &a {
            for seen in s.seen.iter().flatten() {
                assert!(
                    palette.contains(&seen.category.as_str()),
                    "{}",
                    seen.category
                );
                assert!(seen.distance.is_finite() && seen.distance > 0.0);
            }
            front_hits += usize::from(!s.seen[1].is_empty());
            // Every arena piece is a target; each chunk is a window cut after its first stop.
            assert!(!s.expert.is_empty());
            for c in &s.expert {
                assert!(palette.contains(&c.category.as_str()), "{}", c.category);
                assert!((1..=CHUNK).contains(&c.actions.len()));
                let stop = c.actions.iter().position(|&a| a == Action::Stop);
                assert!(
                    stop.is_none_or(|k| k + 1 == c.actions.len()),
                    "{:?}",
                    c.actions
                );
            }
        }
        // Half the poses face an object within 2 m; most of those see something ahead.
        assert!(
            front_hits >= 8,
            "only {front_hits} of 24 front views show furniture"
        );
        // Replayed, a chunk that stops ends within the goal radius of its target.
        let mut stops = 0;
        for x in &a {
            let world = World::new(House::generate(
                HouseParams::preset(plan.preset),
                x.house_seed,
            ));
            let g = &world.house.grid;
            for c in x
                .expert
                .iter()
                .filter(|c| c.actions.last() == Some(&Action::Stop))
            {
                let room = world
                    .house
                    .objects
                    .iter()
                    .find(|o| o.category == c.category)
                    .map(|o| o.room.to_string())
                    .unwrap();
                let field = world.field(&c.category, &room).unwrap();
                let end = c
                    .actions
                    .iter()
                    .fold(x.state, |s, &act| step(g, s, act).state);
                assert!(field.at(g, end.x, end.z) < world.house.params.tasks.goal_radius);
                stops += 1;
            }
        }
        assert!(stops > 0, "no pose is within reach of a target");
        assert_ne!(
            perception_house_seed(Preset::Arena, 0, 0),
            perception_house_seed(Preset::Arena, 1, 0)
        );
    }
}
