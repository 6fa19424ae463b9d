//! Where an output may be replaced.
//!
//! Reports, models, figures and recordings are written to a temporary file and renamed into
//! place (or, for the recorder, rotated by renames), so a failure never leaves half a file.
//! A rename replaces whatever the path named. When the path is a device or a pipe
//! (`--out /dev/null`, a FIFO a user reads from) that would destroy it: run as root, a rename
//! onto `/dev/null` leaves a regular file there, and every later program that discards its
//! output into it, or reads it as an empty input, sees the text others wrote. Such a target
//! is written in place instead, and never renamed.

use std::path::Path;

/// True when `path` exists and is neither a regular file nor a folder (a character or block
/// device, a FIFO, a socket), following symbolic links: an output that must be opened and
/// written in place, never replaced by a rename.
pub fn is_special(path: &Path) -> bool {
    std::fs::metadata(path).is_ok_and(|m| !m.is_file() && !m.is_dir())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_is_special_and_a_file_a_folder_or_nothing_is_not() {
        assert!(is_special(Path::new("/dev/null")));
        let dir = std::env::temp_dir();
        assert!(!is_special(&dir));
        let f = dir.join(format!("outfile-test-{}", std::process::id()));
        assert!(!is_special(&f));
        std::fs::write(&f, b"x").unwrap();
        assert!(!is_special(&f));
        std::fs::remove_file(&f).unwrap();
    }
}
