//! `quantize`: PyTorch safetensors in, int8 blob out; float/int8 evaluation and detection.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = quantize_tool::cli::Cli::parse();
    match quantize_tool::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", quantize_tool::cli::error_line(&e));
            ExitCode::from(2)
        }
    }
}
