//! The binary's side of the command line: its arguments ([`args`]) and the glue from each
//! command to the library's entry points (printing, files, signals). Errors are `anyhow`
//! here only; [`exit_code`] maps them to 64 by their type.
//!
//! Everything the commands print to stdout goes through [`outln!`] and [`out!`], so that a
//! closed stdout (`damage-monitor score F | head`) ends the command quietly
//! ([`StdoutClosed`], exit 0, as ripgrep does) instead of `println!`'s panic. SIGPIPE is left
//! ignored, as Rust starts every program: restoring its default would also let a write to a
//! peer that hung up kill `serve` without its shutdown, log flush and report.

/// `writeln!` to stdout inside a function returning `anyhow::Result`: a closed pipe returns
/// [`StdoutClosed`], any other failure an error naming stdout.
macro_rules! outln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout(), $($arg)*).map_err($crate::cli::stdout_error)?
    }};
}

/// `writeln!` to stderr for what a person reads (progress, warnings): a stderr that cannot be
/// written (a closed pipe) loses the line, never the command (`eprintln!` would panic).
macro_rules! errln {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        let _ = writeln!(std::io::stderr(), $($arg)*);
    }};
}

/// `write!` to stdout, as [`outln!`] (only the simulator's tools print without a newline).
#[cfg(feature = "sim")]
macro_rules! out {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        write!(std::io::stdout(), $($arg)*).map_err($crate::cli::stdout_error)?
    }};
}

pub mod args;
pub mod serve;
#[cfg(feature = "sim")]
pub mod tools;
#[cfg(feature = "train")]
pub mod train;

use anyhow::{Context, Result, bail};

use damage_monitor::shutdown::Shutdown;

/// Exit code for a bad command line, configuration, input file or model (sysexits
/// EX_USAGE), so systemd does not restart a service that cannot start.
pub const EX_USAGE: u8 = 64;

/// A command-line value out of range: exit code 64.
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// Stdout was closed under the command (the reader of a pipe went away): the command stops
/// and exits 0 without a message.
#[derive(Debug)]
pub struct StdoutClosed;

impl std::fmt::Display for StdoutClosed {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str("standard output closed")
    }
}

impl std::error::Error for StdoutClosed {}

/// The error of a failed write to stdout: [`StdoutClosed`] for a broken pipe.
pub fn stdout_error(e: std::io::Error) -> anyhow::Error {
    if e.kind() == std::io::ErrorKind::BrokenPipe {
        StdoutClosed.into()
    } else {
        anyhow::Error::new(e).context("cannot write to standard output")
    }
}

/// Whether `e` is stdout closed under the command: a quiet stop, not a failure.
pub fn is_stdout_closed(e: &anyhow::Error) -> bool {
    e.chain().any(|c| c.is::<StdoutClosed>())
}

/// The exit code of an error: 64 when anything in its chain is the user's input (a command
/// line value, a configuration, a model file, a recording, a signing key, a simulator input),
/// 1 otherwise.
pub fn exit_code(e: &anyhow::Error) -> u8 {
    use damage_monitor::{config, daemon, model, replay, tlog};
    let usage = e.chain().any(|c| {
        c.is::<UsageError>()
            || c.is::<config::ConfigError>()
            || c.is::<config::SigningKeyError>()
            || c.is::<model::ModelError>()
            || c.is::<model::LoadError>()
            || c.is::<replay::RecordingError>()
            || c.is::<tlog::TlogError>()
            || matches!(c.downcast_ref(), Some(daemon::DaemonError::Config(_)))
            || tool_usage(c)
    });
    if usage { EX_USAGE } else { 1 }
}

#[cfg(feature = "sim")]
fn tool_usage(c: &(dyn std::error::Error + 'static)) -> bool {
    use damage_monitor::{bench::BenchError, demo::DemoError, sim::SimError};
    c.is::<SimError>()
        || matches!(c.downcast_ref(), Some(BenchError::Options(_)))
        || matches!(c.downcast_ref(), Some(DemoError::Options(_)))
        || train_usage(c)
}

#[cfg(not(feature = "sim"))]
fn tool_usage(_: &(dyn std::error::Error + 'static)) -> bool {
    false
}

#[cfg(feature = "train")]
fn train_usage(c: &(dyn std::error::Error + 'static)) -> bool {
    use damage_monitor::train::pipeline::TrainError;
    matches!(c.downcast_ref(), Some(TrainError::Config(_)))
}

#[cfg(all(feature = "sim", not(feature = "train")))]
fn train_usage(_: &(dyn std::error::Error + 'static)) -> bool {
    false
}

/// The error and its causes on one line, each cause once: the library's errors name their
/// source in their own message too (so a log line is whole), and a cause already said is not
/// repeated.
pub fn describe(e: &anyhow::Error) -> String {
    let mut text = String::new();
    for cause in e.chain() {
        let c = cause.to_string();
        if text.is_empty() {
            text = c;
        } else if !text.contains(&c) {
            text.push_str(": ");
            text.push_str(&c);
        }
    }
    text
}

/// A shutdown token set by SIGINT or SIGTERM; a second signal while stopping exits at once.
/// The one place signals are set up.
pub fn interrupt_token() -> Result<Shutdown> {
    use signal_hook::consts::{SIGINT, SIGTERM};
    let shutdown = Shutdown::new();
    for sig in [SIGTERM, SIGINT] {
        signal_hook::flag::register_conditional_shutdown(sig, 1, shutdown.flag())
            .context("signal handler")?;
        signal_hook::flag::register(sig, shutdown.flag()).context("signal handler")?;
    }
    Ok(shutdown)
}

/// The folder of `path` ("." for a bare file name) and the temporary file beside it that
/// [`write_atomically`] writes first.
#[cfg(feature = "sim")]
fn temporary_beside(path: &std::path::Path) -> Result<(&std::path::Path, std::path::PathBuf)> {
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(std::path::Path::new("."));
    let name = path
        .file_name()
        .with_context(|| format!("{} is not a file path", path.display()))?;
    let tmp = dir.join(format!(
        ".{}.tmp{}",
        name.to_string_lossy(),
        std::process::id()
    ));
    Ok((dir, tmp))
}

/// Refuse, before any long work, an output file `write_atomically` could not write at the
/// end: its folder must exist and take a new file (the temporary one, created and removed
/// again), and the path must not be a folder. A [`UsageError`] naming `flag` and the path.
#[cfg(feature = "sim")]
pub fn check_output_path(flag: &str, path: &std::path::Path) -> Result<()> {
    let refuse = |why: String| UsageError(format!("{flag} {}: {why}", path.display()));
    if path.is_dir() {
        bail!(refuse("is a folder, not a file".into()));
    }
    if damage_monitor::outfile::is_special(path) {
        // A device or a pipe is written in place (`write_atomically`), and not opened here:
        // opening a FIFO waits for its reader, and closing it again ends the reader's input.
        return Ok(());
    }
    let (dir, tmp) = temporary_beside(path).map_err(|e| refuse(e.to_string()))?;
    if !dir.is_dir() {
        bail!(refuse(format!(
            "the folder {} does not exist",
            dir.display()
        )));
    }
    match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true)
        .open(&tmp)
    {
        Ok(_) => {
            let _ = std::fs::remove_file(&tmp);
            Ok(())
        }
        Err(e) => bail!(refuse(format!(
            "cannot create a file in {}: {e}",
            dir.display()
        ))),
    }
}

/// Write `bytes` to `path` through a temporary file in the same directory and a rename, so a
/// failure never leaves a half-written file behind. A device or a pipe (`/dev/null`) is
/// written in place: a rename would replace it ([`damage_monitor::outfile`]).
#[cfg(feature = "sim")]
pub fn write_atomically(
    path: &std::path::Path,
    write: impl FnOnce(&mut dyn std::io::Write) -> std::io::Result<()>,
) -> Result<()> {
    if damage_monitor::outfile::is_special(path) {
        let result = (|| -> std::io::Result<()> {
            let f = std::fs::OpenOptions::new().write(true).open(path)?;
            let mut w = std::io::BufWriter::new(f);
            write(&mut w)?;
            w.into_inner().map_err(|e| e.into_error())?;
            Ok(())
        })();
        return result.with_context(|| format!("cannot write {}", path.display()));
    }
    let (_, tmp) = temporary_beside(path)?;
    let result = (|| -> std::io::Result<()> {
        let f = std::fs::File::create(&tmp)?;
        let mut w = std::io::BufWriter::new(f);
        write(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = result {
        let _ = std::fs::remove_file(&tmp);
        return Err(e).with_context(|| format!("cannot write {}", path.display()));
    }
    Ok(())
}

/// Write `v` as pretty JSON to `path`, atomically.
#[cfg(feature = "sim")]
pub fn write_json<T: serde::Serialize>(path: &std::path::Path, v: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(v).context("encode JSON")?;
    write_atomically(path, |w| {
        w.write_all(text.as_bytes())?;
        w.write_all(b"\n")
    })
}

/// An alert rule given to `flag` as `PROBABILITY:STEPS[,CLASS=PROBABILITY:STEPS...]`.
pub fn parse_rule(flag: &str, r: &str) -> Result<damage_monitor::model::rule::Rule> {
    damage_monitor::model::rule::Rule::parse(r)
        .map_err(|e| UsageError(format!("{flag} {r}: {e}")).into())
}

/// Hold `model` to the alert rule given to `--rule`; refused for a gated model, whose members
/// each keep their own.
pub fn set_rule(model: &mut damage_monitor::model::Model, r: &str) -> Result<()> {
    if model.gated.is_some() {
        bail!(UsageError(format!(
            "--rule {r}: the model is gated, and each of its members keeps its own rule"
        )));
    }
    model.rule = parse_rule("--rule", r)?;
    Ok(())
}

/// [`set_rule`] on each of `models` that takes one: a gated model keeps its members' rules
/// (said on stderr); refused only when none takes it.
pub fn set_rule_all(models: &mut [damage_monitor::model::Model], r: &str) -> Result<()> {
    let gated = models.iter().filter(|m| m.gated.is_some()).count();
    if gated == models.len() {
        return set_rule(&mut models[0], r);
    }
    for m in models.iter_mut().filter(|m| m.gated.is_none()) {
        set_rule(m, r)?;
    }
    if gated > 0 {
        errln!(
            "--rule {r}: applied to the {} model(s) that are not gated; the gated one(s) keep their members' rules",
            models.len() - gated
        );
    }
    Ok(())
}

/// Refuse a replay speed outside (0, 10000].
pub fn check_speed(speed: f64) -> Result<()> {
    if !(speed.is_finite() && speed > 0.0 && speed <= 10_000.0) {
        bail!(UsageError(format!("--speed {speed} must be in (0, 10000]")));
    }
    Ok(())
}

/// The address of a `udpout:HOST:PORT` destination.
pub fn udpout(s: &str) -> Result<std::net::SocketAddr> {
    match s.parse::<damage_monitor::link::Endpoint>() {
        Ok(damage_monitor::link::Endpoint::UdpOut(a)) => Ok(a),
        Ok(other) => Err(UsageError(format!("--to {other}: expected udpout:HOST:PORT")).into()),
        Err(e) => Err(UsageError(format!("--to {e}")).into()),
    }
}

/// Send timed frames to `to` (once, or until interrupted with `repeat`); returns frames sent.
pub fn stream_frames(
    frames: &[(f64, Vec<u8>)],
    to: std::net::SocketAddr,
    speed: f64,
    repeat: bool,
) -> Result<u64> {
    let bind: std::net::SocketAddr = if to.ip().is_loopback() {
        (to.ip(), 0).into()
    } else {
        ([0, 0, 0, 0], 0).into()
    };
    let socket = std::net::UdpSocket::bind(bind).context("cannot open a UDP socket")?;
    let shutdown = interrupt_token()?;
    let mut sent = 0;
    let mut passes = 0u64;
    loop {
        sent += damage_monitor::replay::send_frames(&socket, to, frames, speed, &shutdown)
            .with_context(|| format!("cannot send to {to}"))?;
        passes += 1;
        if !repeat || shutdown.is_triggered() {
            break;
        }
        errln!("pass {passes} done ({sent} frames so far); starting again");
    }
    Ok(sent)
}
