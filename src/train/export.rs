//! The training windows of the paper's protocol as NumPy files, for the peer benchmarks
//! (`benches/peers/compare.py`): the same rows [`super::pipeline::train`] stacks for a
//! [`TrainConfig`] (same seeds, flights, window plan, fitted feature scales and
//! [`crate::features::extract`]), as raw feature vectors before the PCA, with their labels, and
//! the same for the windows of the configuration's test set.
//!
//! [`export_windows`] writes into a directory:
//!
//! | file | content |
//! |---|---|
//! | `X_train.npy` | `f32`, `n_train x d`, C order: one training window per row |
//! | `y_train.npy` | `i32`, `n_train`: class index in [`DamageCase::ALL`] order |
//! | `X_test.npy`, `y_test.npy` | the same for the planned windows of the test set (`cfg.set(2, ..)`), featurised with the training scales |
//! | `meta.json` | feature kind, dimension, rate, window, class names, seeds, counts, the feature spec, and the hyper-parameters of the PCA and forest `train` would fit |
//!
//! The `.npy` files are NumPy format version 1.0 (magic `\x93NUMPY`, a little-endian `u16`
//! header length, a Python-literal header dict padded with spaces to a multiple of 64 bytes and
//! ended by a newline, then the raw little-endian data), readable by `numpy.load`. Every file is
//! written to a temporary name in the directory and renamed, so an error never leaves a
//! half-written file under the final name.
//!
//! The number of PCA components in `meta.json` is the one `train` would keep: when the feature
//! spec fitted here equals the shipped model's (`models/gtm-bank45.bin`, the same training data)
//! it is taken from that model, otherwise the CPVE rule is run on the exported matrix with
//! [`super::pca::fit_pca`], exactly as `train` does.

use std::fs;
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

use super::dataset::{self, Labeling, Onset};
use super::pipeline::{self, TrainConfig, TrainError};
use crate::model::file::class_names;
use crate::telemetry::DamageCase;

/// Version of the export's layout, recorded in `meta.json`.
pub const EXPORT_FORMAT_VERSION: u32 = 1;

/// What [`export_windows`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportSummary {
    /// The directory written to.
    pub out_dir: PathBuf,
    /// Rows of `X_train.npy`.
    pub train_windows: usize,
    /// Rows of `X_test.npy`.
    pub test_windows: usize,
    /// Columns of both matrices (features per window).
    pub n_features: usize,
    /// PCA components `train` keeps for this configuration (recorded in `meta.json`).
    pub n_components: usize,
    /// Where that number came from: `"shipped model"` or `"CPVE rule on the exported windows"`.
    pub n_components_source: &'static str,
    /// The files written, in the order written.
    pub files: Vec<PathBuf>,
}

/// Why [`export_windows`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ExportError {
    /// The configuration was refused, or the training flights could not be simulated (the
    /// checks and messages of [`pipeline::train`]).
    #[error("training set: {0}")]
    Train(#[from] TrainError),
    /// A test flight could not be simulated.
    #[error("test set: {0}")]
    TestSet(#[source] crate::sim::SimError),
    /// Counting the PCA components failed.
    #[error("PCA: {0}")]
    Pca(#[source] super::pca::PcaError),
    /// The embedded shipped model does not load.
    #[error("shipped model: {0}")]
    ShippedModel(#[source] crate::model::LoadError),
    /// A file or the directory could not be written.
    #[error("{}: {what}: {source}", path.display())]
    Io {
        /// The file or directory.
        path: PathBuf,
        /// What was being done.
        what: &'static str,
        /// The error.
        #[source]
        source: io::Error,
    },
}

/// Export the training and test windows of `cfg` to `out_dir` (created if missing; existing
/// files of the same names are replaced). See the module docs for the files.
///
/// Memory: the training flights and one window matrix (`f32`) at a time, plus, when the
/// configuration is not the shipped model's, the PCA fit's centred `f64` copy.
///
/// # Errors
/// [`ExportError`] naming the stage, or the file and the problem.
pub fn export_windows(cfg: &TrainConfig, out_dir: &Path) -> Result<ExportSummary, ExportError> {
    let prepared = pipeline::prepare(cfg)?;
    fs::create_dir_all(out_dir).map_err(|source| ExportError::Io {
        path: out_dir.to_path_buf(),
        what: "cannot create the directory",
        source,
    })?;
    let mut files = Vec::new();
    let [train_seed, val_seed, test_seed, forest_seed] = cfg.seeds();
    let spec = &prepared.spec;

    let pb = pipeline::stage(cfg.progress, "building the training window matrix");
    let w = dataset::windows(&prepared.flights, spec, &prepared.plan, cfg.labeling);
    pb.finish_with_message(format!("training window matrix {} x {}", w.n, w.p));
    let (n_train, p) = (w.n, w.p);
    let train_counts = class_counts(&w.y);
    files.push(write_f32(out_dir, "X_train.npy", &w.x, n_train, p)?);
    files.push(write_labels(out_dir, "y_train.npy", &w.y)?);
    let window_offsets_s: Vec<f64> = {
        let mut probe = prepared.flights[0].clone();
        probe.onset_s = cfg.window_s;
        probe.flight.t0_s = 0.0;
        prepared
            .plan
            .ends(&probe)
            .iter()
            .map(|t| t - cfg.window_s)
            .collect()
    };
    let train_flights = prepared.flights.len();
    drop(prepared.flights);

    let shipped = crate::model::shipped_model().map_err(ExportError::ShippedModel)?;
    let same_as_shipped = shipped.features == *spec
        && shipped.provenance.train_seed == train_seed
        && shipped.provenance.train_windows as usize == n_train
        && shipped.provenance.cpve_threshold == cfg.cpve_threshold;
    let (n_components, n_components_source) = if same_as_shipped {
        (shipped.projection.n_components(), "shipped model")
    } else {
        let pb = pipeline::stage(cfg.progress, "counting the PCA components (CPVE rule)");
        let fit = super::pca::fit_pca(&w.x, n_train, p, cfg.cpve_threshold, None)
            .map_err(ExportError::Pca)?;
        pb.finish_with_message(format!("PCA keeps {} components", fit.n_components));
        (fit.n_components, "CPVE rule on the exported windows")
    };
    drop(w);

    let test_set = cfg.set(2, cfg.test_flights_per_class);
    let (n_test, test_counts, test_flights) = if cfg.test_flights_per_class > 0 {
        let pb = pipeline::bar(cfg.progress, "simulating the test flights");
        let test =
            dataset::simulate_set_with_progress(&test_set, &pb).map_err(ExportError::TestSet)?;
        pb.finish_with_message(format!("simulated {} test flights", test.len()));
        let t = dataset::windows(&test, spec, &prepared.plan, cfg.labeling);
        files.push(write_f32(out_dir, "X_test.npy", &t.x, t.n, p)?);
        files.push(write_labels(out_dir, "y_test.npy", &t.y)?);
        (t.n, class_counts(&t.y), test.len())
    } else {
        files.push(write_f32(out_dir, "X_test.npy", &[], 0, p)?);
        files.push(write_labels(out_dir, "y_test.npy", &[])?);
        (0, vec![0; DamageCase::ALL.len()], 0)
    };

    let mtry = ((n_components as f64).sqrt().floor() as usize).max(1);
    let meta = serde_json::json!({
        "export_format_version": EXPORT_FORMAT_VERSION,
        "crate_version": env!("CARGO_PKG_VERSION"),
        "feature_kind": spec.kind.name(),
        "n_features": p,
        "dtype": {"X": "float32", "y": "int32"},
        "sample_rate_hz": cfg.rate_hz,
        "window_s": cfg.window_s,
        "window_samples": spec.window_samples,
        "tick_period_s": cfg.tick_period_s,
        "feature_spec": spec,
        "classes": class_names(),
        "labeling": labeling_name(cfg.labeling),
        "seed": cfg.seed,
        "seeds": {"train": train_seed, "validation": val_seed, "test": test_seed, "forest": forest_seed},
        "onset_s": onset_json(cfg.onset),
        "duration_s": cfg.duration_s,
        "turbulence": cfg.turbulence.name(),
        "sensor_noise": cfg.sensor_noise,
        "window_end_offsets_after_onset_s": window_offsets_s,
        "train": {
            "flights": train_flights,
            "flights_per_class": cfg.flights_per_class,
            "windows": n_train,
            "class_counts": train_counts,
        },
        "test": {
            "flights": test_flights,
            "flights_per_class": cfg.test_flights_per_class,
            "windows": n_test,
            "class_counts": test_counts,
        },
        "hyperparameters": {
            "pca_centre": "column mean",
            "pca_scale": false,
            "cpve_threshold": cfg.cpve_threshold,
            "n_components": n_components,
            "n_components_source": n_components_source,
            "n_trees": cfg.n_trees,
            "mtry": mtry,
            "mtry_rule": "floor(sqrt(n_components)), at least 1",
            "min_node_size": 1,
            "bootstrap": true,
            "bootstrap_size": "n_train (with replacement)",
            "criterion": "gini",
            "forest_seed": forest_seed,
        },
        "shipped_model": {
            "file": "models/gtm-bank45.bin",
            "same_training_windows": same_as_shipped,
            "n_features": shipped.features.n_features(),
            "n_components": shipped.projection.n_components(),
            "n_trees": shipped.forest.n_trees(),
            "train_windows": shipped.provenance.train_windows,
            "cpve_threshold": shipped.provenance.cpve_threshold,
            "rule": {"probability": shipped.rule.probability, "steps": shipped.rule.steps},
        },
        "files": files.iter().filter_map(|f| f.file_name()).map(|f| f.to_string_lossy().into_owned()).collect::<Vec<_>>(),
    });
    let text = serde_json::to_string_pretty(&meta).map_err(|e| ExportError::Io {
        path: out_dir.join("meta.json"),
        what: "cannot encode",
        source: io::Error::other(e),
    })?;
    files.push(write_file(out_dir, "meta.json", |w| {
        w.write_all(text.as_bytes())?;
        w.write_all(b"\n")
    })?);
    Ok(ExportSummary {
        out_dir: out_dir.to_path_buf(),
        train_windows: n_train,
        test_windows: n_test,
        n_features: p,
        n_components,
        n_components_source,
        files,
    })
}

/// Number of rows of each class, [`DamageCase::ALL`] order.
fn class_counts(y: &[u16]) -> Vec<usize> {
    let mut c = vec![0usize; DamageCase::ALL.len()];
    for &l in y {
        if let Some(n) = c.get_mut(l as usize) {
            *n += 1;
        }
    }
    c
}

fn labeling_name(l: Labeling) -> &'static str {
    match l {
        Labeling::Paper => "paper",
        Labeling::Honest => "honest",
    }
}

fn onset_json(o: Onset) -> serde_json::Value {
    match o {
        Onset::Fixed(t) => serde_json::json!(t),
        Onset::Range(a, b) => serde_json::json!([a, b]),
        Onset::Never => serde_json::Value::Null,
    }
}

/// The header of a version 1.0 `.npy` file of a C-order array of `descr` (e.g. `<f4`) and
/// `shape`: magic, version, header length, the dict padded with spaces and ended by `\n` so
/// that the data starts at a multiple of 64 bytes.
fn npy_header(descr: &str, shape: &[usize]) -> Vec<u8> {
    let shape_text = match shape {
        [n] => format!("({n},)"),
        _ => format!(
            "({})",
            shape
                .iter()
                .map(|s| s.to_string())
                .collect::<Vec<_>>()
                .join(", ")
        ),
    };
    let mut dict =
        format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_text}, }}");
    // 6 magic + 2 version + 2 length bytes, then the dict and its newline.
    let unpadded = 10 + dict.len() + 1;
    dict.extend(std::iter::repeat_n(
        ' ',
        unpadded.next_multiple_of(64) - unpadded,
    ));
    dict.push('\n');
    let mut h = Vec::with_capacity(10 + dict.len());
    h.extend_from_slice(b"\x93NUMPY\x01\x00");
    // Version 1.0 holds the length in a u16; a dict of a 2-D shape is far below that.
    h.extend_from_slice(&(dict.len() as u16).to_le_bytes());
    h.extend_from_slice(dict.as_bytes());
    h
}

/// Write `name` in `dir` through a temporary file, renamed when complete.
fn write_file(
    dir: &Path,
    name: &str,
    write: impl FnOnce(&mut BufWriter<fs::File>) -> io::Result<()>,
) -> Result<PathBuf, ExportError> {
    let path = dir.join(name);
    if crate::outfile::is_special(&path) {
        // A device or a pipe is written in place, never renamed over (`crate::outfile`).
        let result = (|| -> io::Result<()> {
            let mut w =
                BufWriter::with_capacity(1 << 20, fs::OpenOptions::new().write(true).open(&path)?);
            write(&mut w)?;
            w.into_inner().map_err(|e| e.into_error())?;
            Ok(())
        })();
        return result
            .map(|()| path.clone())
            .map_err(|source| ExportError::Io {
                path,
                what: "cannot write",
                source,
            });
    }
    let tmp = dir.join(format!(".{name}.tmp{}", std::process::id()));
    let result = (|| -> io::Result<()> {
        let mut w = BufWriter::with_capacity(1 << 20, fs::File::create(&tmp)?);
        write(&mut w)?;
        let f = w.into_inner().map_err(|e| e.into_error())?;
        f.sync_all()?;
        fs::rename(&tmp, &path)
    })();
    match result {
        Ok(()) => Ok(path),
        Err(source) => {
            let _ = fs::remove_file(&tmp);
            Err(ExportError::Io {
                path,
                what: "cannot write",
                source,
            })
        }
    }
}

/// Write an `n x p` row-major `f32` matrix as `.npy`.
fn write_f32(
    dir: &Path,
    name: &str,
    x: &[f32],
    n: usize,
    p: usize,
) -> Result<PathBuf, ExportError> {
    debug_assert_eq!(x.len(), n * p);
    write_file(dir, name, |w| {
        w.write_all(&npy_header("<f4", &[n, p]))?;
        for v in x {
            w.write_all(&v.to_le_bytes())?;
        }
        Ok(())
    })
}

/// Write class indices as a 1-D `i32` `.npy`.
fn write_labels(dir: &Path, name: &str, y: &[u16]) -> Result<PathBuf, ExportError> {
    write_file(dir, name, |w| {
        w.write_all(&npy_header("<i4", &[y.len()]))?;
        for &v in y {
            w.write_all(&i32::from(v).to_le_bytes())?;
        }
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::FeatureSpec;

    /// Parse a version 1.0 header back: (descr, fortran_order, shape, data offset).
    fn parse_header(b: &[u8]) -> (String, bool, Vec<usize>, usize) {
        assert_eq!(&b[..6], b"\x93NUMPY");
        assert_eq!(&b[6..8], &[1, 0]);
        let len = u16::from_le_bytes([b[8], b[9]]) as usize;
        let start = 10 + len;
        assert_eq!(start % 64, 0, "data must start on a 64-byte boundary");
        let dict = std::str::from_utf8(&b[10..start]).unwrap();
        assert!(dict.ends_with('\n'));
        let field = |key: &str| {
            let i = dict.find(&format!("'{key}': ")).unwrap() + key.len() + 4;
            dict[i..].to_string()
        };
        let descr = field("descr");
        let descr = descr[1..].split('\'').next().unwrap().to_string();
        let fortran = field("fortran_order").starts_with("True");
        let shape = field("shape");
        let shape: Vec<usize> = shape[1..shape.find(')').unwrap()]
            .split(',')
            .map(str::trim)
            .filter(|s| !s.is_empty())
            .map(|s| s.parse().unwrap())
            .collect();
        (descr, fortran, shape, start)
    }

    #[test]
    fn npy_header_is_numpys_and_round_trips() {
        // The exact bytes numpy 2.x writes for np.save(f, np.zeros((2, 3), '<f4')).
        let h = npy_header("<f4", &[2, 3]);
        let dict = "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }";
        let mut expect = b"\x93NUMPY\x01\x00\x76\x00".to_vec();
        expect.extend_from_slice(dict.as_bytes());
        expect.extend(std::iter::repeat_n(b' ', 128 - 10 - dict.len() - 1));
        expect.push(b'\n');
        assert_eq!(h, expect);

        for shape in [vec![2usize, 3], vec![0, 4576], vec![6600, 13013], vec![7]] {
            let (descr, fortran, got, start) = parse_header(&npy_header("<f4", &shape));
            assert_eq!((descr.as_str(), fortran, got), ("<f4", false, shape));
            assert_eq!(start % 64, 0);
        }
        let (descr, _, shape, _) = parse_header(&npy_header("<i4", &[5]));
        assert_eq!((descr.as_str(), shape), ("<i4", vec![5]));
    }

    #[test]
    fn small_arrays_round_trip_through_files() {
        let dir = std::env::temp_dir().join(format!("dm-export-npy-{}", std::process::id()));
        fs::create_dir_all(&dir).unwrap();
        let x = [1.0f32, -2.5, 3.25, f32::MIN_POSITIVE, 0.0, 1e30];
        let path = write_f32(&dir, "x.npy", &x, 2, 3).unwrap();
        let b = fs::read(&path).unwrap();
        let (descr, fortran, shape, start) = parse_header(&b);
        assert_eq!((descr.as_str(), fortran, shape), ("<f4", false, vec![2, 3]));
        let back: Vec<f32> = b[start..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        assert_eq!(back, x);
        let path = write_labels(&dir, "y.npy", &[0, 5, 3]).unwrap();
        let b = fs::read(&path).unwrap();
        let (descr, _, shape, start) = parse_header(&b);
        assert_eq!((descr.as_str(), shape), ("<i4", vec![3]));
        assert_eq!(&b[start..], &[0, 0, 0, 0, 5, 0, 0, 0, 3, 0, 0, 0]);
        assert!(!dir.join(".x.npy.tmp").exists());
        fs::remove_dir_all(&dir).unwrap();
    }

    /// A tiny protocol: the exported training rows are exactly the matrix `train` fits, since
    /// the PCA refitted on them gives the trained model's basis bit for bit.
    #[test]
    fn exported_windows_are_the_ones_train_fits() {
        let mut cfg = TrainConfig::paper(11);
        cfg.flights_per_class = 1;
        cfg.validation_flights_per_class = 1;
        cfg.test_flights_per_class = 1;
        cfg.n_trees = 3;
        let dir = std::env::temp_dir().join(format!("dm-export-{}", std::process::id()));
        let s = export_windows(&cfg, &dir).unwrap();
        let out = pipeline::train(&cfg).unwrap();
        let m = &out.model;
        assert_eq!(s.train_windows, m.provenance.train_windows as usize);
        assert_eq!(s.n_features, m.features.n_features());
        assert_eq!(s.n_components, m.projection.n_components());
        assert_eq!(s.n_components_source, "CPVE rule on the exported windows");
        assert_eq!(s.test_windows, 66);

        let b = fs::read(dir.join("X_train.npy")).unwrap();
        let (_, _, shape, start) = parse_header(&b);
        assert_eq!(shape, vec![s.train_windows, s.n_features]);
        let x: Vec<f32> = b[start..]
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes(c.try_into().unwrap()))
            .collect();
        let fit =
            super::super::pca::fit_pca(&x, shape[0], shape[1], cfg.cpve_threshold, None).unwrap();
        assert_eq!(fit, out.pca);

        let meta: serde_json::Value =
            serde_json::from_slice(&fs::read(dir.join("meta.json")).unwrap()).unwrap();
        assert_eq!(meta["n_features"], s.n_features);
        assert_eq!(meta["hyperparameters"]["n_trees"], 3);
        assert_eq!(meta["classes"][5], "tail");
        let spec: FeatureSpec = serde_json::from_value(meta["feature_spec"].clone()).unwrap();
        assert_eq!(spec, m.features);
        let y = fs::read(dir.join("y_train.npy")).unwrap();
        let (_, _, shape, start) = parse_header(&y);
        assert_eq!(shape, vec![s.train_windows]);
        assert_eq!((y.len() - start) / 4, s.train_windows);
        fs::remove_dir_all(&dir).unwrap();
    }
}
