//! `fantasyvln pretrain`: domain pretraining of the tiny base on perception questions about
//! simulator views (what each view shows, where an object is); `OUT/base` is then named in a
//! training config's `model.base_adapter`.

use std::path::PathBuf;

use pretrain::{pretrain, Config, HouseViews};
use umcot::pretrain::PretrainConfig;
use umcot::train::RunOptions;

/// Arguments of `fantasyvln pretrain`.
#[derive(clap::Args)]
pub struct Args {
    /// Run directory (config, checkpoints, metrics, `base/`, `heldout.json`).
    #[arg(long)]
    out: PathBuf,
    /// Continue from the newest checkpoint under `--out` (the settings must be the same).
    #[arg(long)]
    resume: bool,
    /// House preset of the perception houses: arena, studio, small or default.
    #[arg(long, default_value = "arena")]
    preset: String,
    /// Training houses.
    #[arg(long, default_value_t = HouseViews::default().houses)]
    houses: usize,
    /// Held-out houses scored at the end (0: none).
    #[arg(long, default_value_t = HouseViews::default().heldout_houses)]
    heldout_houses: usize,
    /// Poses per house (half of them face an object within 2 m).
    #[arg(long, default_value_t = HouseViews::default().poses_per_house)]
    poses_per_house: usize,
    /// Views are resized to at most this side squared before the vision tower (multiple of 28).
    #[arg(long, default_value_t = PretrainConfig::default().model.image_side, value_parser = super::flags::image_side)]
    image_side: usize,
    /// Seed of the random-init base and of the houses, poses, questions and data order.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Iterations.
    #[arg(long, default_value_t = PretrainConfig::default().steps, value_parser = super::flags::steps)]
    steps: usize,
    /// Questions per iteration.
    #[arg(long, default_value_t = PretrainConfig::default().batch_size, value_parser = super::flags::count)]
    batch_size: usize,
    /// Peak learning rate.
    #[arg(long, default_value_t = PretrainConfig::default().lr)]
    lr: f64,
    /// Iterations between checkpoints.
    #[arg(long, default_value_t = PretrainConfig::default().checkpoint_every, value_parser = super::flags::period)]
    checkpoint_every: usize,
    /// How "where is" is asked: `short` (right after the views), `mission` (inside the
    /// navigation prompt, about the current target of a two-target mission), `act` (that
    /// prompt answered with the expert's first actions towards the target) or `mix` (all of
    /// them, each pose asked every question).
    #[arg(long, default_value = "short")]
    locate_form: umcot::pretrain::LocateForm,
    /// Print the final report as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `fantasyvln pretrain`.
pub fn run(args: Args) -> anyhow::Result<i32> {
    // Pretraining is one process: a launcher's WORLD_SIZE > 1 is refused before anything runs
    // (several copies would contend for the one run directory).
    umcot::train::dist::DistEnv::from_env()?.ensure_single("fantasyvln pretrain")?;
    let base = PretrainConfig::default();
    let cfg = Config {
        method: PretrainConfig {
            model: umcot::navmodel::ModelSpec {
                seed: args.seed,
                image_side: args.image_side,
                ..base.model
            },
            seed: args.seed,
            steps: args.steps,
            batch_size: args.batch_size,
            lr: args.lr,
            checkpoint_every: args.checkpoint_every,
            locate_form: args.locate_form,
            ..base
        },
        houses: HouseViews {
            preset: args.preset,
            houses: args.houses,
            heldout_houses: args.heldout_houses,
            poses_per_house: args.poses_per_house,
            ..HouseViews::default()
        },
    };
    let report = pretrain(
        &cfg,
        &args.out,
        RunOptions {
            resume: args.resume,
            progress: !args.json,
            stop_after: None,
            allow_config_change: false,
        },
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "pretrained {} steps: loss {:.4} -> {:.4}; base {}",
            report.steps,
            report.initial_loss,
            report.final_loss,
            report.base_dir.display()
        );
        if let Some(h) = &report.heldout {
            println!(
                "held-out houses ({} questions): loss {:.4}, token accuracy {:.3}, \"where is\" exact {:.3}, descriptions exact {:.3}",
                h.questions, h.loss, h.token_acc, h.locate_exact, h.describe_exact
            );
        }
    }
    Ok(0)
}
