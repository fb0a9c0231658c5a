//! `quantize`: PyTorch safetensors in, int8 blob out; float/int8 evaluation and detection.

use std::process::ExitCode;

use clap::Parser;

fn main() -> ExitCode {
    let cli = match quantize_tool::cli::Cli::try_parse() {
        Ok(cli) => cli,
        // --help and --version print to stdout and succeed.
        Err(e) if !e.use_stderr() => e.exit(),
        // Every error is one line on stderr and exit status 2, as for the commands' own.
        Err(e) => {
            eprintln!("{}", quantize_tool::cli::clap_error_line(&e));
            return ExitCode::from(2);
        }
    };
    match quantize_tool::cli::run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("error: {}", quantize_tool::cli::error_line(&e));
            ExitCode::from(2)
        }
    }
}
