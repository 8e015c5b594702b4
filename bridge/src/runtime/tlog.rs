//! `.tlog` writer: for every MAVLink frame in or out, an 8-byte big-endian count of
//! microseconds since the Unix epoch followed by the raw frame, as MAVProxy and QGroundControl
//! write it (pymavlink's `mavutil.mavlink_connection(path)` reads it back).

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// Why the log could not be written.
#[derive(Debug, thiserror::Error)]
pub enum TlogError {
    /// Create or write failed.
    #[error("tlog {path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The cause.
        source: std::io::Error,
    },
}

/// An open `.tlog`.
#[derive(Debug)]
pub struct Tlog {
    path: PathBuf,
    out: BufWriter<File>,
}

impl Tlog {
    /// Create (truncate) `path`.
    ///
    /// # Errors
    /// [`TlogError::Io`] if the file cannot be created.
    pub fn create(path: &Path) -> Result<Self, TlogError> {
        let file = File::create(path).map_err(|source| TlogError::Io {
            path: path.to_owned(),
            source,
        })?;
        Ok(Self {
            path: path.to_owned(),
            out: BufWriter::with_capacity(1 << 16, file),
        })
    }

    /// Append one frame stamped with `at`.
    ///
    /// # Errors
    /// [`TlogError::Io`] on a write failure.
    pub fn write(&mut self, at: SystemTime, frame: &[u8]) -> Result<(), TlogError> {
        let us = at
            .duration_since(UNIX_EPOCH)
            .map_or(0, |d| u64::try_from(d.as_micros()).unwrap_or(u64::MAX));
        self.out
            .write_all(&us.to_be_bytes())
            .and_then(|()| self.out.write_all(frame))
            .map_err(|source| TlogError::Io {
                path: self.path.clone(),
                source,
            })
    }

    /// Flush buffered frames to the file.
    ///
    /// # Errors
    /// [`TlogError::Io`] on a write failure.
    pub fn flush(&mut self) -> Result<(), TlogError> {
        self.out.flush().map_err(|source| TlogError::Io {
            path: self.path.clone(),
            source,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn record_is_timestamp_then_frame() {
        let dir = std::env::temp_dir().join(format!("flotilla-tlog-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("t.tlog");
        let mut t = Tlog::create(&path).unwrap();
        let at = UNIX_EPOCH + std::time::Duration::from_micros(0x0102_0304_0506);
        t.write(at, &[0xfd, 1, 2]).unwrap();
        t.flush().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(bytes, [0, 0, 1, 2, 3, 4, 5, 6, 0xfd, 1, 2]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
