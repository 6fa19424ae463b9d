//! The integration tests: one binary, one module per area.

/// The tick path allocates nothing (a counting global allocator).
mod alloc;

#[global_allocator]
static ALLOC: alloc::Counting = alloc::Counting;

/// Shared helpers: scratch directories and running the binary.
mod util;

/// The command line: output files, bad input, exit codes.
mod cli;
/// The daemon end to end on loopback.
mod daemon;
/// Random and mutated datagrams through ingest (proptest).
mod ingest_props;
/// The model file, the shipped model and a small end-to-end training.
mod model_file;
/// Recorded flights: .tlog, replay on both clocks, recording, kill -9.
mod replay;
/// The simulator's physics against the public GTM figures and NASA's example runs.
mod sim_physics;
/// The soak: ten minutes of live flights and ten hours on the telemetry clock.
mod soak;
/// TCP, serial, a 10x flood, NAMED_VALUE_FLOAT and SET_MESSAGE_INTERVAL.
mod transports;
