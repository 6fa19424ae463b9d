//! MAVLink telemetry logs (`.tlog`), the format QGroundControl and MAVProxy write: each frame
//! preceded by its 8-byte big-endian timestamp in microseconds since the Unix epoch (UTC).
//!
//! ```text
//! offset size field
//! 0      8    time the frame was received, us since 1970-01-01 UTC (u64, big-endian)
//! 8      n    one MAVLink 1 (0xFE ...) or MAVLink 2 (0xFD ...) frame, as on the wire
//! 8+n    ...  the next record
//! ```
//!
//! [`read`] parses a whole log; [`Writer`] appends records; [`Recorder`] is the daemon's
//! recording of what it ingests, with size-based rotation and an fsync on rotation and on
//! shutdown.

use std::fs::{File, OpenOptions};
use std::io::{self, BufWriter, Write};
use std::path::{Path, PathBuf};

/// Why a log could not be read.
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: io::Error,
    },
    /// A record does not start a MAVLink frame where one must start.
    #[error(
        "{path}: byte {offset}: expected a MAVLink frame start (0xFE or 0xFD) after the 8-byte timestamp, found {found:#04x}; not a .tlog or corrupt"
    )]
    BadFrame {
        /// The file.
        path: PathBuf,
        /// Offset of the frame start.
        offset: usize,
        /// The byte found there.
        found: u8,
    },
    /// The log holds no frame.
    #[error("{path}: no MAVLink frames")]
    Empty {
        /// The file.
        path: PathBuf,
    },
}

/// A parsed log: every frame with its timestamp.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Tlog {
    /// Frames in file order: (timestamp, us since the epoch; the frame's bytes).
    pub frames: Vec<(u64, Vec<u8>)>,
    /// Bytes at the end that did not hold a whole record (a recording cut off by a crash).
    pub truncated_tail_bytes: usize,
    /// Bytes inside the log that held no record (corruption), skipped to the next place
    /// where records start again ([`parse`]).
    pub skipped_bytes: usize,
    /// Places where bytes were skipped.
    pub resyncs: usize,
}

/// Length of the frame starting at `b[0]`, if `b` holds its header.
pub fn frame_len(b: &[u8]) -> Option<usize> {
    match *b.first()? {
        0xFE => Some(6 + *b.get(1)? as usize + 2),
        0xFD => {
            let signed = *b.get(2)? & 0x01 != 0;
            Some(10 + *b.get(1)? as usize + 2 + if signed { 13 } else { 0 })
        }
        _ => None,
    }
}

/// How far a record found after corruption may be from the last good one's time, us: an hour
/// back, a day on.
const RESYNC_BACK_US: u64 = 3_600_000_000;
const RESYNC_AHEAD_US: u64 = 86_400_000_000;

/// The length of the whole record (timestamp and frame) at `i`, if one starts there.
fn record_at(bytes: &[u8], i: usize) -> Option<usize> {
    let n = frame_len(bytes.get(i + 8..)?)?;
    (i + 8 + n <= bytes.len()).then_some(8 + n)
}

fn stamp(bytes: &[u8], i: usize) -> u64 {
    let mut ts = [0u8; 8];
    ts.copy_from_slice(&bytes[i..i + 8]);
    u64::from_be_bytes(ts)
}

/// Whether records start again at `j` after corruption: a record there whose time is near
/// `last_us` (the last good record's, if any), followed by another such record or by the
/// end of the log.
fn resumes_at(bytes: &[u8], j: usize, last_us: Option<u64>) -> bool {
    let near = |i: usize| {
        last_us.is_none_or(|l| {
            let t = stamp(bytes, i);
            t.saturating_add(RESYNC_BACK_US) >= l && t <= l.saturating_add(RESYNC_AHEAD_US)
        })
    };
    let Some(n) = record_at(bytes, j) else {
        return false;
    };
    if !near(j) {
        return false;
    }
    let k = j + n;
    k == bytes.len() || record_at(bytes, k).is_some_and(|_| near(k))
}

/// Parse a log held in memory (`path` names it in errors). A record cut short at the end is
/// not an error: it is reported in [`Tlog::truncated_tail_bytes`]. Where a frame must start
/// and does not (a corrupt stretch, as a radio link or a ground station's crash can leave),
/// the bytes up to the next place where records start again are skipped and counted
/// ([`Tlog::skipped_bytes`], [`Tlog::resyncs`]): the next place holding a record whose time
/// is within an hour before or a day after the last good one, followed by another such record.
///
/// # Errors
/// [`TlogError::BadFrame`] (the first bad offset) when no record can be found, or when more
/// of the log is skipped than read (not a .tlog); [`TlogError::Empty`].
pub fn parse(bytes: &[u8], path: &Path) -> Result<Tlog, TlogError> {
    let mut out = Tlog::default();
    let mut first_bad: Option<usize> = None;
    let mut last_us: Option<u64> = None;
    let mut read_bytes = 0usize;
    let mut i = 0;
    while i < bytes.len() {
        if i + 8 + 3 > bytes.len() {
            out.truncated_tail_bytes = bytes.len() - i;
            break;
        }
        let start = i + 8;
        let Some(n) = record_at(bytes, i) else {
            // No frame start, or a frame longer than the log: corruption, unless nothing
            // after it holds a record (then it is a tail cut off).
            if frame_len(&bytes[start..]).is_none() {
                first_bad.get_or_insert(start);
            }
            let Some(j) = (i + 1..bytes.len()).find(|&j| resumes_at(bytes, j, last_us)) else {
                out.truncated_tail_bytes = bytes.len() - i;
                break;
            };
            out.skipped_bytes += j - i;
            out.resyncs += 1;
            i = j;
            continue;
        };
        let t = stamp(bytes, i);
        out.frames.push((t, bytes[start..i + n].to_vec()));
        last_us = Some(t);
        read_bytes += n;
        i += n;
    }
    let refuse = |offset: usize| TlogError::BadFrame {
        path: path.to_path_buf(),
        offset,
        found: bytes[offset],
    };
    match first_bad {
        Some(o) if out.frames.is_empty() || out.skipped_bytes > read_bytes => Err(refuse(o)),
        _ if out.frames.is_empty() => Err(TlogError::Empty {
            path: path.to_path_buf(),
        }),
        _ => Ok(out),
    }
}

/// Read and parse a log file.
///
/// # Errors
/// As [`parse`], or [`TlogError::Io`].
pub fn read(path: &Path) -> Result<Tlog, TlogError> {
    let bytes = std::fs::read(path).map_err(|source| TlogError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    parse(&bytes, path)
}

/// Appends records to a log.
#[derive(Debug)]
pub struct Writer<W: Write> {
    out: W,
    /// Bytes written.
    pub bytes: u64,
}

impl<W: Write> Writer<W> {
    /// A writer onto `out`.
    pub fn new(out: W) -> Writer<W> {
        Writer { out, bytes: 0 }
    }

    /// One record.
    ///
    /// # Errors
    /// The writer's error.
    pub fn record(&mut self, t_us: u64, frame: &[u8]) -> io::Result<()> {
        self.out.write_all(&t_us.to_be_bytes())?;
        self.out.write_all(frame)?;
        self.bytes += 8 + frame.len() as u64;
        Ok(())
    }

    /// The underlying writer.
    pub fn into_inner(self) -> W {
        self.out
    }

    /// The underlying writer, borrowed.
    pub fn get_mut(&mut self) -> &mut W {
        &mut self.out
    }
}

/// Now, us since the Unix epoch.
pub fn now_us() -> u64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros() as u64)
        .unwrap_or(0)
}

/// The daemon's recording: appends to `path`; when it would grow past `rotate_bytes` it is
/// fsynced, renamed to `path.1` (older ones shift to `.2`, `.3` ...; beyond `keep_files` they
/// are deleted) and a fresh file is started. A device or a pipe (`/dev/null`) is written and
/// never rotated: a rename would replace it ([`crate::outfile`]). Write errors are counted,
/// never fatal: recording must not stop monitoring.
#[derive(Debug)]
pub struct Recorder {
    path: PathBuf,
    rotate_bytes: u64,
    keep_files: usize,
    /// False for a device or a pipe, which is never renamed.
    rotates: bool,
    w: Option<Writer<BufWriter<File>>>,
    /// Bytes in the current file.
    pub file_bytes: u64,
    /// Frames recorded.
    pub frames: u64,
    /// Files rotated out.
    pub rotations: u64,
    /// Write, sync or rename errors.
    pub errors: u64,
}

impl Recorder {
    /// Open (append to) `path`.
    ///
    /// # Errors
    /// The file cannot be opened.
    pub fn open(path: &Path, rotate_bytes: u64, keep_files: usize) -> io::Result<Recorder> {
        let f = OpenOptions::new().create(true).append(true).open(path)?;
        let meta = f.metadata()?;
        let file_bytes = meta.len();
        Ok(Recorder {
            path: path.to_path_buf(),
            rotate_bytes: rotate_bytes.max(1024),
            keep_files,
            rotates: meta.is_file(),
            w: Some(Writer::new(BufWriter::with_capacity(64 * 1024, f))),
            file_bytes,
            frames: 0,
            rotations: 0,
            errors: 0,
        })
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Record one frame received at `t_us`.
    pub fn record(&mut self, t_us: u64, frame: &[u8]) {
        let n = 8 + frame.len() as u64;
        if self.rotates && self.file_bytes > 0 && self.file_bytes + n > self.rotate_bytes {
            self.rotate();
        }
        match self.w.as_mut().map(|w| w.record(t_us, frame)) {
            Some(Ok(())) => {
                self.file_bytes += n;
                self.frames += 1;
            }
            _ => self.errors += 1,
        }
    }

    fn rotated(&self, k: usize) -> PathBuf {
        let mut s = self.path.clone().into_os_string();
        s.push(format!(".{k}"));
        PathBuf::from(s)
    }

    fn rotate(&mut self) {
        if self.sync().is_err() {
            self.errors += 1;
        }
        self.w = None;
        if self.keep_files == 0 {
            let _ = std::fs::remove_file(&self.path);
        } else {
            let _ = std::fs::remove_file(self.rotated(self.keep_files));
            for k in (1..self.keep_files).rev() {
                let from = self.rotated(k);
                if from.exists() && std::fs::rename(&from, self.rotated(k + 1)).is_err() {
                    self.errors += 1;
                }
            }
            if std::fs::rename(&self.path, self.rotated(1)).is_err() {
                self.errors += 1;
            }
        }
        self.rotations += 1;
        self.file_bytes = 0;
        match OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.path)
        {
            Ok(f) => self.w = Some(Writer::new(BufWriter::with_capacity(64 * 1024, f))),
            Err(e) => {
                self.errors += 1;
                tracing::error!(error = %e, path = %self.path.display(), "Cannot reopen the telemetry recording");
            }
        }
    }

    /// Flush and fsync the current file (on rotation and on shutdown).
    ///
    /// # Errors
    /// The flush or sync error.
    pub fn sync(&mut self) -> io::Result<()> {
        if let Some(w) = self.w.as_mut() {
            w.get_mut().flush()?;
            if self.rotates {
                // A device or a pipe has nothing to sync (fsync fails on /dev/null).
                w.get_mut().get_ref().sync_all()?;
            }
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(seq: u8, len: u8) -> Vec<u8> {
        let mut f = vec![0xFD, len, 0, 0, seq, 1, 1, 30, 0, 0];
        f.extend(std::iter::repeat_n(7u8, len as usize + 2));
        f
    }

    #[test]
    fn records_round_trip_and_a_cut_tail_is_reported_not_fatal() {
        let mut w = Writer::new(Vec::new());
        w.record(1_700_000_000_000_000, &frame(0, 28)).unwrap();
        w.record(1_700_000_000_005_000, &frame(1, 12)).unwrap();
        let mut bytes = w.into_inner();
        // The 8-byte big-endian timestamp comes first.
        assert_eq!(&bytes[..8], &1_700_000_000_000_000u64.to_be_bytes());
        assert_eq!(bytes[8], 0xFD);
        let t = parse(&bytes, Path::new("a.tlog")).unwrap();
        assert_eq!(t.frames.len(), 2);
        assert_eq!(t.frames[1], (1_700_000_000_005_000, frame(1, 12)));
        bytes.extend_from_slice(&[0, 0, 0, 1, 2, 3, 4, 5, 0xFD, 40]);
        let t = parse(&bytes, Path::new("a.tlog")).unwrap();
        assert_eq!((t.frames.len(), t.truncated_tail_bytes), (2, 10));
        let e = parse(b"this is not a tlog at all", Path::new("b.csv")).unwrap_err();
        assert!(
            e.to_string().contains("b.csv") && e.to_string().contains("byte 8"),
            "{e}"
        );
        assert!(matches!(
            parse(b"", Path::new("c")),
            Err(TlogError::Empty { .. })
        ));
    }

    #[test]
    fn a_corrupt_stretch_is_skipped_to_where_records_start_again_and_counted() {
        let t0 = 1_700_000_000_000_000u64;
        let rec = |t: u64, seq: u8| {
            let mut w = Writer::new(Vec::new());
            w.record(t, &frame(seq, 20)).unwrap();
            w.into_inner()
        };
        let (a, b, c) = (rec(t0, 0), rec(t0 + 5_000, 1), rec(t0 + 10_000, 2));
        // Five bytes of junk between two records.
        let bytes = [a.clone(), vec![1, 2, 3, 4, 5], b.clone(), c.clone()].concat();
        let t = parse(&bytes, Path::new("a.tlog")).unwrap();
        assert_eq!(t.frames.len(), 3);
        assert_eq!(t.frames[1], (t0 + 5_000, frame(1, 20)));
        assert_eq!(
            (t.skipped_bytes, t.resyncs, t.truncated_tail_bytes),
            (5, 1, 0)
        );
        // Junk before the first record: the first record followed by another is where the
        // log starts.
        let t = parse(
            &[vec![9, 9, 9], a.clone(), b.clone()].concat(),
            Path::new("a"),
        )
        .unwrap();
        assert_eq!((t.frames.len(), t.skipped_bytes), (2, 3));
        // A frame start inside the junk whose time is years from the last good record's is
        // not taken for a record.
        let fake = rec(5, 7);
        let bytes = [a.clone(), vec![0x42], fake.clone(), b.clone(), c.clone()].concat();
        let t = parse(&bytes, Path::new("a.tlog")).unwrap();
        assert_eq!(
            t.frames.iter().map(|f| f.1[4]).collect::<Vec<_>>(),
            [0, 1, 2]
        );
        assert_eq!((t.skipped_bytes, t.resyncs), (1 + fake.len(), 1));
        // Junk at the end is a tail that holds no record.
        let t = parse(
            &[a.clone(), b.clone(), vec![0x42; 30]].concat(),
            Path::new("a"),
        )
        .unwrap();
        assert_eq!(
            (t.frames.len(), t.skipped_bytes, t.truncated_tail_bytes),
            (2, 0, 30)
        );
        // A record with a timestamp near the top of u64 is no record either, and the frame
        // start its last timestamp byte (0xFE) seems to give, longer than the log, is no cut
        // tail when records follow.
        let far = rec(u64::MAX - 1, 8);
        let t = parse(
            &[a.clone(), vec![0x42], far, b.clone()].concat(),
            Path::new("a"),
        )
        .unwrap();
        assert_eq!(t.frames.iter().map(|f| f.1[4]).collect::<Vec<_>>(), [0, 1]);
        // More junk than records: not a .tlog, refused at the first bad byte.
        let e = parse(
            &[a.clone(), vec![0x42; 500], b].concat(),
            Path::new("d.tlog"),
        )
        .unwrap_err();
        assert!(
            matches!(e, TlogError::BadFrame { offset, found: 0x42, .. } if offset == a.len() + 8),
            "{e}"
        );
    }

    #[test]
    fn a_recording_into_a_pipe_is_written_in_place_and_never_rotated() {
        use std::io::Read;
        use std::os::unix::fs::FileTypeExt;
        let dir = std::env::temp_dir().join(format!("dm-rec-fifo-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ingest.tlog");
        let made = std::process::Command::new("mkfifo")
            .arg(&path)
            .status()
            .unwrap();
        assert!(made.success());
        let reader = {
            let path = path.clone();
            std::thread::spawn(move || {
                let mut all = Vec::new();
                File::open(&path).unwrap().read_to_end(&mut all).unwrap();
                all.len()
            })
        };
        let mut r = Recorder::open(&path, 2000, 2).unwrap();
        let f = frame(0, 40); // 60 bytes with the timestamp
        for k in 0..200u64 {
            r.record(k, &f);
        }
        r.sync().unwrap();
        assert_eq!((r.frames, r.rotations, r.errors), (200, 0, 0));
        drop(r);
        assert_eq!(reader.join().unwrap(), 200 * 60);
        assert!(std::fs::metadata(&path).unwrap().file_type().is_fifo());
        assert!(!dir.join("ingest.tlog.1").exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn the_recorder_rotates_by_size_and_keeps_the_newest_files() {
        let dir = std::env::temp_dir().join(format!("dm-rec-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("ingest.tlog");
        let mut r = Recorder::open(&path, 2000, 2).unwrap();
        let f = frame(0, 40); // 52 bytes, 60 with the timestamp
        for k in 0..200u64 {
            r.record(k, &f);
        }
        r.sync().unwrap();
        assert_eq!(r.frames, 200);
        assert_eq!(r.errors, 0);
        assert!(r.rotations >= 5, "{}", r.rotations);
        let sizes: Vec<u64> = ["ingest.tlog", "ingest.tlog.1", "ingest.tlog.2"]
            .iter()
            .map(|n| std::fs::metadata(dir.join(n)).unwrap().len())
            .collect();
        assert!(sizes.iter().all(|s| *s <= 2000 && s % 60 == 0), "{sizes:?}");
        assert!(!dir.join("ingest.tlog.3").exists());
        // The newest frames are in the current file, and every file parses.
        let cur = read(&path).unwrap();
        assert_eq!(cur.frames.last().unwrap().0, 199);
        assert!(read(&dir.join("ingest.tlog.2")).is_ok());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
