//! Command-line parsing (clap derive) and dispatch. Parsed arguments are turned into the
//! validated configuration types of each command before any work starts.

use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Result};
use clap::{Args, Parser, Subcommand, ValueEnum};

use crate::calibrate::Method;
use crate::eval::{self, EvalConfig};
use crate::pipeline::{self, QuantizeConfig};

/// `quantize`: PyTorch safetensors in, a calibrated int8 blob out; evaluation and detection.
#[derive(Debug, Parser)]
#[command(name = "quantize", version, about, args_conflicts_with_subcommands = true)]
pub struct Cli {
    /// Sub-command; without one, `quantize` quantizes `--weights` into `--out`.
    #[command(subcommand)]
    pub command: Option<Command>,
    /// Arguments of the default (quantize) command.
    #[command(flatten)]
    pub quantize: QuantizeArgs,
}

/// The sub-commands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Evaluate the float reference (and, with --blob, the int8 runtime) on a Cornell-format folder.
    Eval(EvalArgs),
}

/// Calibration range method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MethodArg {
    /// Full observed range.
    Minmax,
    /// `--percentile` of each tail.
    Percentile,
    /// Clipping range minimising the quantization MSE.
    Mse,
}

/// Arguments of the default command: quantize a state dict into a blob.
#[derive(Debug, Args)]
pub struct QuantizeArgs {
    /// PyTorch state_dict (.safetensors).
    #[arg(long)]
    pub weights: Option<PathBuf>,
    /// Cornell-format calibration folder.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Output blob (.egq); written atomically, with a report `<out>.report.json` beside it.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Architecture (`eca-graspnet` or `grconvnet3`); inferred from the keys when absent.
    #[arg(long)]
    pub arch: Option<String>,
    /// Network input size (square crop), a multiple of 4.
    #[arg(long, default_value_t = 224)]
    pub size: usize,
    /// Calibration method.
    #[arg(long, value_enum, default_value_t = MethodArg::Percentile)]
    pub method: MethodArg,
    /// Percentile for `--method percentile`.
    #[arg(long, default_value_t = 99.99)]
    pub percentile: f64,
}

/// Arguments of `quantize eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// PyTorch state_dict (.safetensors).
    #[arg(long)]
    pub weights: PathBuf,
    /// Int8 blob to evaluate beside the float reference.
    #[arg(long)]
    pub blob: Option<PathBuf>,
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

impl MethodArg {
    /// The calibration method.
    pub fn method(self, percentile: f64) -> Result<Method> {
        Ok(match self {
            MethodArg::Minmax => Method::MinMax,
            MethodArg::Mse => Method::Mse,
            MethodArg::Percentile => {
                if !(50.0..=100.0).contains(&percentile) {
                    bail!("--percentile must be in [50, 100], got {percentile}");
                }
                Method::Percentile(percentile)
            }
        })
    }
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
        None => {
            let cfg = QuantizeConfig::from_args(cli.quantize)?;
            let report = pipeline::run(&cfg)?;
            pipeline::print_report(&report);
            Ok(ExitCode::SUCCESS)
        }
    }
}
