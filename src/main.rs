//! The `damage-monitor` command line: parses, dispatches to the library's entry points
//! (through the glue in `cli`), and maps errors to exit codes.

mod cli;

use std::io::Write as _;
use std::process::ExitCode;

use anyhow::Result;
use clap::Parser;

use cli::args::{Cli, Command};

/// Allocations are counted where `bench` is built, so it can report allocations per tick.
/// The lean onboard build (`--no-default-features`) has no `bench` and the system allocator.
#[cfg(feature = "sim")]
#[global_allocator]
static GLOBAL: damage_monitor::bench::CountingAlloc = damage_monitor::bench::CountingAlloc;

fn dispatch(command: &Command) -> Result<u8> {
    match command {
        Command::Serve(a) => cli::serve::run_serve(a),
        Command::Validate(a) => cli::serve::run_validate(a),
        Command::Score(a) => cli::serve::run_score(a),
        Command::Replay(a) => cli::serve::run_replay(a),
        #[cfg(feature = "sim")]
        Command::Sim(a) => cli::tools::run_sim(a),
        #[cfg(feature = "sim")]
        Command::Survey(a) => cli::tools::run_survey(a),
        #[cfg(feature = "sim")]
        Command::Demo(a) => cli::tools::run_demo(a),
        #[cfg(feature = "sim")]
        Command::Bench(a) => cli::tools::run_bench(a),
        #[cfg(feature = "sim")]
        Command::Soak(a) => cli::tools::run_soak(a),
        #[cfg(feature = "train")]
        Command::Train(a) => cli::train::run_train(a),
        #[cfg(feature = "train")]
        Command::Evaluate(a) => cli::train::run_evaluate(a),
        #[cfg(feature = "train")]
        Command::Gate(a) => cli::train::run_gate(a),
        #[cfg(feature = "train")]
        Command::ExportWindows(a) => cli::train::run_export(a),
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(c) => c,
        Err(e) => {
            let code = if e.use_stderr() { cli::EX_USAGE } else { 0 };
            let _ = e.print();
            return ExitCode::from(code);
        }
    };
    match dispatch(&cli.command) {
        Ok(code) => ExitCode::from(code),
        Err(e) if cli::is_stdout_closed(&e) => ExitCode::SUCCESS,
        Err(e) => {
            // A stderr that cannot be written loses the message, not the exit code.
            let _ = writeln!(std::io::stderr(), "error: {}", cli::describe(&e));
            ExitCode::from(cli::exit_code(&e))
        }
    }
}
