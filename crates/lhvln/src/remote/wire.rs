//! The messages of fvln-env v1: the public wire types, each op's request and reply bodies, and
//! their msgpack encoding and decoding (an error reply decodes to its kind and message).

use std::collections::HashMap;

use anyhow::Context;
use image::RgbImage;
use serde::{Deserialize, Serialize};

use crate::env::Pose;
use crate::episode::{Episode, EpisodeKind, Robot, Target};

/// An array in openpi's numpy encoding (`msgpack_numpy.pack_array`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct NdArray {
    /// Always `true`: marks the map as an array.
    #[serde(rename = "__ndarray__")]
    pub ndarray: bool,
    /// The raw bytes, C order.
    #[serde(with = "serde_bytes")]
    pub data: Vec<u8>,
    /// numpy's `dtype.str`, `"|u1"` for the images here.
    pub dtype: String,
    /// The shape, `[H, W, 3]` for an image.
    pub shape: Vec<usize>,
}

impl NdArray {
    /// An RGB image as a `HxWx3` `uint8` array.
    pub fn from_image(img: &RgbImage) -> NdArray {
        NdArray {
            ndarray: true,
            data: img.as_raw().clone(),
            dtype: "|u1".into(),
            shape: vec![img.height() as usize, img.width() as usize, 3],
        }
    }

    /// The image of a `HxWx3` `uint8` array (sides at most `max_side`); anything else is an
    /// error naming what was received.
    pub fn to_image(&self, max_side: usize) -> anyhow::Result<RgbImage> {
        anyhow::ensure!(
            matches!(self.dtype.as_str(), "|u1" | "<u1" | ">u1" | "u1" | "uint8"),
            "image dtype {:?} is not uint8 (\"|u1\")",
            self.dtype
        );
        let [h, w, c] = self.shape[..] else {
            anyhow::bail!("image shape {:?} is not [H, W, 3]", self.shape);
        };
        anyhow::ensure!(c == 3, "image shape {:?} is not [H, W, 3]", self.shape);
        anyhow::ensure!(
            (1..=max_side).contains(&h) && (1..=max_side).contains(&w),
            "image of {w}x{h} pixels: each side must be 1..={max_side}"
        );
        anyhow::ensure!(
            self.data.len() == h * w * 3,
            "image data holds {} bytes, shape {:?} needs {}",
            self.data.len(),
            self.shape,
            h * w * 3
        );
        RgbImage::from_raw(w as u32, h as u32, self.data.clone()).context("image buffer")
    }
}

/// A pose on the wire.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PoseMsg {
    /// `[x, y, z]` metres, Y up.
    pub position: [f64; 3],
    /// NavGen heading in degrees (180 = identity rotation).
    pub yaw_deg: i32,
}

impl From<Pose> for PoseMsg {
    fn from(p: Pose) -> Self {
        PoseMsg {
            position: p.position,
            yaw_deg: p.yaw_deg,
        }
    }
}

impl From<PoseMsg> for Pose {
    fn from(p: PoseMsg) -> Self {
        Pose {
            position: p.position,
            yaw_deg: p.yaw_deg,
        }
    }
}

/// A target on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TargetMsg {
    /// Object category.
    pub category: String,
    /// Region id.
    pub region: String,
    /// Region label.
    #[serde(default)]
    pub region_name: String,
}

/// An episode on the wire (what a simulator needs; the expert's actions stay home).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeMsg {
    /// Episode id.
    pub id: String,
    /// `lh` or `step`.
    pub kind: EpisodeKind,
    /// `spot` or `stretch`.
    pub robot: Robot,
    /// Scene id.
    pub scene: String,
    /// Instruction.
    pub instruction: String,
    /// One target per stage.
    pub targets: Vec<TargetMsg>,
    /// Expert steps per stage.
    #[serde(default)]
    pub gt_step: Vec<u32>,
    /// The expert's start pose, if known.
    #[serde(default)]
    pub start: Option<PoseMsg>,
}

impl From<&Episode> for EpisodeMsg {
    fn from(e: &Episode) -> Self {
        EpisodeMsg {
            id: e.id.clone(),
            kind: e.kind,
            robot: e.robot,
            scene: e.scene.clone(),
            instruction: e.instruction.clone(),
            targets: e
                .targets
                .iter()
                .map(|t| TargetMsg {
                    category: t.category.clone(),
                    region: t.region.clone(),
                    region_name: t.region_name.clone(),
                })
                .collect(),
            gt_step: e.gt_step.clone(),
            start: e.start.map(PoseMsg::from),
        }
    }
}

impl From<EpisodeMsg> for Episode {
    fn from(e: EpisodeMsg) -> Self {
        Episode {
            id: e.id,
            kind: e.kind,
            robot: e.robot,
            scene: e.scene,
            instruction: e.instruction,
            targets: e
                .targets
                .into_iter()
                .map(|t| Target {
                    category: t.category,
                    region: t.region,
                    region_name: t.region_name,
                })
                .collect(),
            gt_step: e.gt_step,
            start: e.start.map(Pose::from),
            expert_actions: None,
            task_dir: None,
        }
    }
}

/// The three views on the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ViewsMsg {
    /// Camera at +60 degrees.
    pub left: NdArray,
    /// Camera at 0 degrees.
    pub front: NdArray,
    /// Camera at -60 degrees.
    pub right: NdArray,
}

/// What a server says about itself (`hello`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Hello {
    /// Protocol version.
    pub v: u32,
    /// Server name and version.
    pub server: String,
    /// Simulator name (`housesim`, `habitat-sim 0.3.1`, ...).
    pub simulator: String,
    /// Action names in id order.
    pub actions: Vec<String>,
    /// Forward step in metres and turn angles in degrees.
    pub action_space: HashMap<String, f64>,
    /// Views and their side in pixels.
    pub sensors: Sensors,
    /// Success radius in metres.
    pub success_distance: f64,
    /// Global action budget per episode.
    pub max_steps: u32,
}

/// The cameras of a server.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Sensors {
    /// View names in order (`left`, `front`, `right`).
    pub views: Vec<String>,
    /// View side in pixels.
    pub size: u32,
}

/// A protocol error reply.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ErrorMsg {
    /// Always `false`.
    pub ok: bool,
    /// Short kind: `bad_request`, `unknown_op`, `unknown_env`, `env_error`, `too_many_envs`.
    pub error: String,
    /// What went wrong, for a person.
    pub message: String,
}

#[derive(Serialize, Deserialize)]
pub(super) struct OkReply<T> {
    pub(super) ok: bool,
    #[serde(flatten)]
    pub(super) body: T,
}

#[derive(Serialize, Deserialize)]
pub(super) struct EnvReq {
    pub(super) env: u64,
}

#[derive(Serialize, Deserialize)]
pub(super) struct StageReq {
    pub(super) env: u64,
    pub(super) stage: usize,
}

#[derive(Serialize, Deserialize)]
pub(super) struct StepReq {
    pub(super) env: u64,
    pub(super) action: String,
}

#[derive(Serialize, Deserialize)]
pub(super) struct StartReq {
    pub(super) episode: EpisodeMsg,
    pub(super) seed: u64,
}

#[derive(Serialize, Deserialize)]
pub(super) struct ResetReq {
    pub(super) episode: EpisodeMsg,
    pub(super) start: PoseMsg,
}

#[derive(Serialize, Deserialize)]
pub(super) struct EpisodesReq {
    #[serde(default = "default_split")]
    pub(super) split: String,
    #[serde(default)]
    pub(super) step_tasks: bool,
}

fn default_split() -> String {
    "test".into()
}

#[derive(Serialize, Deserialize)]
pub(super) struct EpisodesReply {
    pub(super) episodes: Vec<EpisodeMsg>,
}

#[derive(Serialize, Deserialize)]
pub(super) struct PoseReply {
    pub(super) pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
pub(super) struct ResetReply {
    pub(super) env: u64,
    pub(super) pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
pub(super) struct ObserveReply {
    pub(super) views: ViewsMsg,
    pub(super) pose: PoseMsg,
}

#[derive(Serialize, Deserialize)]
pub(super) struct DistanceReply {
    pub(super) distance: f64,
}

#[derive(Serialize, Deserialize)]
pub(super) struct ActionReply {
    pub(super) action: String,
}

#[derive(Debug, Serialize, Deserialize)]
pub(super) struct Empty {}

pub(super) fn encode<T: Serialize>(v: &T) -> Vec<u8> {
    rmp_serde::to_vec_named(v).expect("protocol messages serialise")
}

pub(super) fn decode_reply<R: serde::de::DeserializeOwned>(bytes: &[u8]) -> anyhow::Result<R> {
    #[derive(Deserialize)]
    struct Status {
        ok: bool,
    }
    let st: Status =
        rmp_serde::from_slice(bytes).context("the reply is not a msgpack map with \"ok\"")?;
    if !st.ok {
        let e: ErrorMsg =
            rmp_serde::from_slice(bytes).context("an error reply without error/message")?;
        anyhow::bail!("{}: {}", e.error, e.message);
    }
    rmp_serde::from_slice(bytes).context("decoding the reply")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ndarray_round_trips_and_refuses_bad_shapes() {
        let img = RgbImage::from_fn(5, 3, |x, y| image::Rgb([x as u8, y as u8, 7]));
        let a = NdArray::from_image(&img);
        assert_eq!(a.shape, vec![3, 5, 3]);
        let bytes = encode(&a);
        let b: NdArray = rmp_serde::from_slice(&bytes).unwrap();
        assert_eq!(b.to_image(16).unwrap(), img);
        assert!(b.to_image(4).unwrap_err().to_string().contains("1..=4"));
        let mut c = b.clone();
        c.shape = vec![3, 5, 4];
        assert!(c
            .to_image(16)
            .unwrap_err()
            .to_string()
            .contains("[H, W, 3]"));
        c.shape = vec![3, 5, 3];
        c.dtype = "<f4".into();
        assert!(c.to_image(16).unwrap_err().to_string().contains("uint8"));
    }
}
