//! # damage-monitor
//!
//! Real-time detection of in-flight damage for NASA's Generic Transport Model (GTM), after
//! "Real-Time Detection of In-flight Aircraft Damage" (PCA of 5 s kinematic windows, a random
//! forest, and a learned probability x persistence rule), built as a service that runs beside
//! the autopilot.
//!
//! ## Data flow
//!
//! ```text
//! telemetry source -> ingest (decode, resample) -> ring -> scorer tick (features -> PCA -> forest -> rule) -> alerts
//!  (link: UDP, TCP, serial;                                   (wall clock, or telemetry clock
//!   replay: .tlog / .csv)                                      for recordings)
//!        ^
//!        |  sim: 6-DOF GTM simulator, five damage cases, Latin hypercube design (a leaf the
//!        |  onboard core never imports)
//! ```
//!
//! ## Module map, in the order of the flow
//!
//! No module imports one below it in this table (`tests/layers.rs` checks it), and no onboard
//! module imports a tool.
//!
//! | layer | module | owns |
//! |---|---|---|
//! | vocabulary | [`telemetry`] | the 13 channels of the paper's Table 1 and the autopilot's 4 commands (names, units, order; [`telemetry::ServoOutput`]: pulse width to command), the classes ([`telemetry::DamageCase`]), the angle helpers, a flight record |
//! | | [`shutdown`], [`stats`], [`tlog`], [`outfile`] | the shutdown token every entry point takes; the one quantile every report uses; the .tlog format and the rotating recorder; which outputs are written in place rather than renamed (devices, pipes) |
//! | pure core | [`ingest`] | bytes -> samples on the model grid (`Pipeline`; a `Choice` of one per model, by the stream's rate): MAVLink and native decoding, assembly, resampling, counters |
//! | | [`features`], [`ring`] | one window -> one feature vector, the same function for training and the daemon; the bounded lock-free handoff, its `WhenFull` policy and drop counter |
//! | | [`model`], [`link`] | inference only: the model file, PCA projection, forest walk, the alert rule, the air gate between a gated model's members; the transports (udpin, udpout, tcpin, tcpout, serial), the I/O shell around [`ingest`] |
//! | | [`scorer`], [`config`] | the monitor's state machine, its allocation-free tick, the telemetry clock; the TOML configuration, its validation and the pipeline it asks for |
//! | | [`alert`] | the alert record and log, STATUSTEXT, HEARTBEAT, NAMED_VALUE_FLOAT and SET_MESSAGE_INTERVAL frames |
//! | service | [`daemon`], [`replay`] | the threads by stage around the pure core; recorded flights: flights as an autopilot sends them, paced sending, offline scoring |
//! | tools (feature `sim`) | `sim`, `plot` | the bundled GTM simulator; the paper's figures |
//! | | `companion`, `bench`, `demo` | a simulated flight as a companion computer receives it (its own message rates, jitter and latency, through [`ingest`]'s pipeline); the tick benchmark, the demo: each returns a typed report |
//! | | `soak` | live flights through the daemon (the paper's turn, or closed-loop missions as a companion receives them), then nominal hours; a typed report |
//! | tools (feature `train`) | `train` | fitting only: dataset, PCA fit, forest fit, threshold search, evaluation through the daemon's scorer, the response survey, the envelope's limits and weight check |
//!
//! The core is pure and synchronous: ingest's pipeline, the features, the scorer and the alert
//! rule are plain functions over borrowed data, so tests, benchmarks, training, offline scoring
//! and the daemon all drive the same code; sockets, files and threads live in [`link`],
//! [`daemon`] and [`replay`].
//!
//! ## Builds
//!
//! The default features (`sim`, `train`) build everything. `--no-default-features` builds the
//! onboard daemon alone (serve, validate, score, replay): no simulator, training, plotting,
//! rayon, faer or indicatif.

pub mod telemetry;

pub mod outfile;
pub mod shutdown;
pub mod stats;
pub mod tlog;

pub mod features;
pub mod ingest;
pub mod ring;

pub mod link;
pub mod model;

pub mod config;
pub mod scorer;

pub mod alert;

pub mod daemon;
pub mod replay;

#[cfg(feature = "sim")]
pub mod plot;
#[cfg(feature = "sim")]
pub mod sim;

#[cfg(feature = "sim")]
pub mod bench;
#[cfg(feature = "sim")]
pub mod companion;
#[cfg(feature = "sim")]
pub mod demo;
#[cfg(feature = "sim")]
pub mod soak;
#[cfg(feature = "train")]
pub mod train;
