//! Command-line parsing (clap derive) and dispatch. Parsed arguments are turned into the
//! validated configuration types of each command before any work starts.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Result;
use clap::{Args, Parser, Subcommand};

use crate::eval::{self, EvalConfig};

/// `quantize`: PyTorch safetensors in, a calibrated int8 blob out; evaluation and detection.
#[derive(Debug, Parser)]
#[command(name = "quantize", version, about, args_conflicts_with_subcommands = true)]
pub struct Cli {
    /// Sub-command; without one, `quantize` quantizes (see `quantize --help`).
    #[command(subcommand)]
    pub command: Option<Command>,
}

/// The sub-commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate the float reference (and, with --blob, the int8 runtime) on a Cornell-format folder.
    Eval(EvalArgs),
}

/// Arguments of `quantize eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// PyTorch state_dict (.safetensors).
    #[arg(long)]
    pub weights: PathBuf,
    /// Cornell-format data folder (searched recursively).
    #[arg(long)]
    pub data: PathBuf,
    /// Write the per-image results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Architecture (`eca-graspnet` or `grconvnet3`); inferred from the keys when absent.
    #[arg(long)]
    pub arch: Option<String>,
    /// Network input size (square crop), a multiple of 4.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
}

/// Runs the parsed command line.
pub fn run(cli: Cli) -> Result<ExitCode> {
    match cli.command {
        Some(Command::Eval(a)) => {
            let cfg = EvalConfig::from_args(a)?;
            let report = eval::run(&cfg)?;
            eval::print_summary(&report);
            if let Some(path) = &cfg.json {
                crate::fsutil::write_atomic(path, serde_json::to_string_pretty(&report)?.as_bytes())?;
                eprintln!("wrote {}", path.display());
            }
            Ok(ExitCode::SUCCESS)
        }
        None => anyhow::bail!("no command given; see `quantize --help`"),
    }
}
