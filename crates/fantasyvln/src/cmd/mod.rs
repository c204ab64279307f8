//! One module per subcommand. Each exposes its clap arguments and `run`, which returns the
//! process exit code (0 success; checks return 1 on FAIL) or an error.

pub mod ablation;
pub mod ablation_stats;
pub mod env_server;
pub mod eval;
pub mod flags;
pub mod metrics;
pub mod model;
pub mod policy;
pub mod prepare;
pub mod pretrain;
pub mod quickstart;
pub mod report;
pub mod serve;
pub mod sim;
pub mod train;
pub mod var;

/// The arguments of a command that runs a job of its own or one of its subcommands:
/// `fantasyvln X --flags` runs the job with `run`, `fantasyvln X sub ...` the subcommand in
/// `cmd` (the job's required flags are then not asked for, and job flags are refused).
#[derive(clap::Args)]
#[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
pub struct JobOrSub<S: clap::Subcommand, R: clap::Args> {
    /// The subcommand, if one is given.
    #[command(subcommand)]
    pub cmd: Option<S>,
    /// The job's flags.
    #[command(flatten)]
    pub run: R,
}
