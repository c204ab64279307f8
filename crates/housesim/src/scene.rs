//! Scene ids and the dataset's generator parameters (`DIR/fantasyvln_sim.json`), from which every
//! house is rebuilt: a house is a pure function of the generator version, preset, dataset seed and
//! scene id.

use std::path::Path;

use anyhow::{bail, Context};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::catalog::fnv1a;
use crate::house::{House, HouseParams, Preset};

/// Generator name stored in the parameter file.
pub const GENERATOR: &str = "fantasyvln-housesim";
/// Generator version: bump when houses, tasks or rendering change.
pub const VERSION: u32 = 1;
/// File name of the generator parameters at the dataset root.
pub const PARAMS_FILE: &str = "fantasyvln_sim.json";

/// Smallest view side the renderer supports (pixels).
pub const MIN_VIEW_SIZE: u32 = 16;
/// Largest view side accepted from a flag or a dataset file (a 2048 px view is 12 MiB).
pub const MAX_VIEW_SIZE: u32 = 2048;

/// Checks a view side against [`MIN_VIEW_SIZE`]..=[`MAX_VIEW_SIZE`]; the error names `what`
/// (a flag or a file's field) and the value.
pub fn check_view_size(size: u32, what: &str) -> anyhow::Result<()> {
    if !(MIN_VIEW_SIZE..=MAX_VIEW_SIZE).contains(&size) {
        bail!("{what} = {size} is out of range ({MIN_VIEW_SIZE}..={MAX_VIEW_SIZE} pixels)");
    }
    Ok(())
}

/// The generator parameters of a dataset (`DIR/fantasyvln_sim.json`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SimParams {
    /// Always [`GENERATOR`].
    pub generator: String,
    /// Generator version ([`VERSION`]).
    pub version: u32,
    /// House size preset.
    pub preset: Preset,
    /// Dataset seed.
    pub seed: u64,
    /// View size in pixels (square).
    pub size: u32,
    /// Tasks generated per scene.
    pub tasks_per_scene: usize,
    /// Scene ids of the dataset.
    pub scenes: Vec<String>,
}

impl SimParams {
    /// Parameters for a new dataset of `n_scenes` scenes.
    pub fn new(
        preset: Preset,
        seed: u64,
        size: u32,
        n_scenes: usize,
        tasks_per_scene: usize,
    ) -> SimParams {
        SimParams {
            generator: GENERATOR.into(),
            version: VERSION,
            preset,
            seed,
            size,
            tasks_per_scene,
            scenes: scene_ids(seed, n_scenes),
        }
    }

    /// Reads `root/fantasyvln_sim.json`; a missing file, bad JSON or an unsupported generator or
    /// version is an error naming the path.
    pub fn read(root: &Path) -> anyhow::Result<SimParams> {
        let path = root.join(PARAMS_FILE);
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "reading {} (the embedded simulator's parameters; was the dataset made by `fantasyvln sim gen`?)",
                path.display()
            )
        })?;
        let p: SimParams =
            serde_json::from_str(&text).with_context(|| format!("parsing {}", path.display()))?;
        if p.generator != GENERATOR {
            bail!(
                "{}: field \"generator\" is {:?}, expected {GENERATOR:?}",
                path.display(),
                p.generator
            );
        }
        if p.version != VERSION {
            bail!(
                "{}: field \"version\" is {}, this build supports {VERSION}",
                path.display(),
                p.version
            );
        }
        check_view_size(p.size, &format!("{}: field \"size\"", path.display()))?;
        if p.scenes.is_empty() {
            bail!("{}: field \"scenes\" is empty", path.display());
        }
        Ok(p)
    }

    /// Writes `root/fantasyvln_sim.json` atomically.
    pub fn write(&self, root: &Path) -> anyhow::Result<()> {
        lhvln::format::io::write_json(&root.join(PARAMS_FILE), self)
    }

    /// The seed of the house of `scene` (a pure function of version, preset, seed and id).
    pub fn house_seed(&self, scene: &str) -> u64 {
        let preset = self.preset.name();
        fnv1a(&format!(
            "{GENERATOR}/{}/{preset}/{}/{scene}",
            self.version, self.seed
        ))
    }

    /// Builds the house of `scene`; an id not in this dataset is an error naming it.
    pub fn house(&self, scene: &str) -> anyhow::Result<House> {
        if !self.scenes.iter().any(|s| s == scene) {
            bail!(
                "unknown scene id {scene:?}: not one of the {} scenes of this dataset ({})",
                self.scenes.len(),
                self.scenes.join(", ")
            );
        }
        Ok(House::generate(
            HouseParams::preset(self.preset),
            self.house_seed(scene),
        ))
    }

    /// The batch folder name of a scene's tasks: train `batch_1`, val `batch_6`, test `batch_7`
    /// (the official config's batch groups).
    pub fn batch_of(scene: &str) -> anyhow::Result<&'static str> {
        let n = lhvln::format::scene_number(scene)?;
        Ok(match lhvln::format::Split::of(n) {
            lhvln::format::Split::Train => "batch_1",
            lhvln::format::Split::Val => "batch_6",
            _ => "batch_7",
        })
    }
}

/// How many of `n` scenes go to train, val and test (about 70/10/20, each split non-empty once
/// `n >= 3`).
pub fn split_counts(n: usize) -> (usize, usize, usize) {
    if n == 0 {
        return (0, 0, 0);
    }
    let val = if n >= 3 {
        ((n as f64 * 0.1).round() as usize).max(1)
    } else {
        0
    };
    let test = if n >= 2 {
        ((n as f64 * 0.2).round() as usize).max(1)
    } else {
        0
    };
    (n - val - test, val, test)
}

/// Scene ids `"<5-digit number>-<11 letters>"`: train numbers below 700, val 700-799, test from
/// 800, with a seeded HM3D-like hash suffix.
pub fn scene_ids(seed: u64, n: usize) -> Vec<String> {
    let (tr, va, te) = split_counts(n);
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5ce7_e1d5);
    const ALPHA: &[u8] = b"ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz0123456789";
    let mut out = Vec::with_capacity(n);
    let mut push = |num: usize, rng: &mut ChaCha8Rng| {
        let suffix: String = (0..11)
            .map(|_| ALPHA[rng.random_range(0..ALPHA.len())] as char)
            .collect();
        out.push(format!("{num:05}-{suffix}"));
    };
    for i in 0..tr {
        push(i * 699 / tr.max(1), &mut rng);
    }
    for i in 0..va {
        push(700 + i * 99 / va.max(1), &mut rng);
    }
    for i in 0..te {
        push(800 + i, &mut rng);
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn split_rule() {
        assert_eq!(split_counts(10), (7, 1, 2));
        assert_eq!(split_counts(3), (1, 1, 1));
        let ids = scene_ids(11, 10);
        assert_eq!(ids.len(), 10);
        let nums: Vec<u32> = ids
            .iter()
            .map(|s| lhvln::format::scene_number(s).unwrap())
            .collect();
        assert_eq!(nums.iter().filter(|&&n| n < 700).count(), 7);
        assert_eq!(nums.iter().filter(|&&n| (700..800).contains(&n)).count(), 1);
        assert_eq!(nums.iter().filter(|&&n| n >= 800).count(), 2);
        let mut dedup = ids.clone();
        dedup.sort();
        dedup.dedup();
        assert_eq!(dedup.len(), 10);
        assert_eq!(ids, scene_ids(11, 10));
        assert_ne!(ids, scene_ids(12, 10));
    }

    #[test]
    fn params_round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let err = SimParams::read(dir.path()).unwrap_err();
        assert!(format!("{err:#}").contains(PARAMS_FILE), "{err:#}");
        let p = SimParams::new(Preset::Small, 5, 64, 3, 1);
        p.write(dir.path()).unwrap();
        assert_eq!(SimParams::read(dir.path()).unwrap(), p);
        let err = p.house("00123-nothere").unwrap_err();
        assert!(format!("{err:#}").contains("00123-nothere"));
        std::fs::write(dir.path().join(PARAMS_FILE), "{\"generator\": 3").unwrap();
        let err = SimParams::read(dir.path()).unwrap_err();
        assert!(format!("{err:#}").contains(PARAMS_FILE));
    }
}
