//! The `skinrig` command line. `anyhow` lives here only; the library returns typed errors.

mod cli;

use std::process::ExitCode;

use clap::Parser;

#[global_allocator]
static ALLOC: cli::alloc::Counting = cli::alloc::Counting;

fn main() -> ExitCode {
    let args = cli::Cli::parse();
    cli::init_logging(args.verbose);
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => match e.downcast_ref::<cli::NoResult>() {
            Some(n) => {
                eprintln!("skinrig: {n}");
                ExitCode::from(2)
            }
            None => {
                eprintln!("error: {}", cli::error_chain(&e));
                ExitCode::FAILURE
            }
        },
    }
}
