//! The benchmark's scene splits (train < 700, val 700-799, test >= 800) and the scene number
//! they go by.

use anyhow::{bail, Context};

/// A scene split of the benchmark (`split_by_scene: True`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Split {
    /// Scene id < 700.
    Train,
    /// 700 <= scene id < 800.
    Val,
    /// Scene id >= 800 (HM3D val scenes, unseen).
    Test,
    /// Every scene.
    All,
}

impl Split {
    /// Whether a scene number belongs to the split.
    pub fn contains(self, scene_number: u32) -> bool {
        match self {
            Split::Train => scene_number < 700,
            Split::Val => (700..800).contains(&scene_number),
            Split::Test => scene_number >= 800,
            Split::All => true,
        }
    }

    /// The split of a scene number (never `All`).
    pub fn of(scene_number: u32) -> Split {
        if scene_number < 700 {
            Split::Train
        } else if scene_number < 800 {
            Split::Val
        } else {
            Split::Test
        }
    }
}

impl std::str::FromStr for Split {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> anyhow::Result<Split> {
        Ok(match s {
            "train" => Split::Train,
            "val" | "valid" => Split::Val,
            "test" => Split::Test,
            "all" => Split::All,
            _ => bail!("unknown split {s:?} (expected train, val, test or all)"),
        })
    }
}

/// The integer prefix of a scene id (`"00800-TEEsavR23oF"` gives 800).
pub fn scene_number(scene: &str) -> anyhow::Result<u32> {
    let digits: String = scene.chars().take_while(|c| c.is_ascii_digit()).collect();
    digits
        .parse()
        .with_context(|| format!("scene id {scene:?} does not start with a number"))
}
