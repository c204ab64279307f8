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
