//! MAVLink 2 message signing (<https://mavlink.io/en/guide/message_signing.html>).
//!
//! A signed frame carries 13 more bytes after the CRC: link id (1), timestamp (6, little endian,
//! units of 10 us since 2015-01-01 00:00 UTC) and the first 6 bytes of
//! `SHA-256(key || frame up to and including the timestamp)`. The hash is mavlink's
//! (`MAVLinkV2MessageRaw::calculate_signature`); the state around it is ours, so that it is
//! allocation-free and takes its clock as an argument:
//! - [`Signer`]: outgoing timestamps strictly increase (at least +1 per frame, never behind the wall clock).
//! - [`Verifier`]: per stream (link id, system, component) a timestamp must exceed the last accepted
//!   one (replay protection); a new stream more than one minute behind our clock is refused (the
//!   spec's rule, the same constant as pymavlink's). Streams live in a fixed table.
//!
//! The key comes from a file that must be exactly 32 bytes and not readable by group or others.

use std::os::unix::fs::PermissionsExt;
use std::path::Path;

use mavlink::MAVLinkV2MessageRaw;
use thiserror::Error;

/// Key length, bytes (the spec's secret key).
pub const KEY_LEN: usize = 32;
/// Bytes a signature adds to a frame: link id, 6-byte timestamp, 6-byte signature.
pub const SIGNATURE_LEN: usize = 13;
/// A new stream may start at most this far behind our clock: one minute in 10 us units (spec).
pub const NEW_STREAM_MAX_AGE: u64 = 60 * 100_000;
/// Streams (link id, system, component) remembered for replay protection.
pub const MAX_STREAMS: usize = 16;
/// Seconds from the Unix epoch to the signing epoch, 2015-01-01 00:00:00 UTC (spec).
pub const SIGNING_EPOCH_UNIX_S: u64 = 1_420_070_400;
/// Largest 48-bit timestamp.
const TIMESTAMP_MASK: u64 = (1 << 48) - 1;

/// Why a key file was refused.
#[derive(Debug, Error)]
pub enum SigningError {
    /// The file could not be opened or read.
    #[error("mavlink.signing_key_file {path}: {source}")]
    Io {
        /// The path.
        path: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// Group or others may read or write the file.
    #[error(
        "mavlink.signing_key_file {path}: mode {mode:04o} lets group/others access it (chmod 600)"
    )]
    Permissions {
        /// The path.
        path: String,
        /// Its permission bits.
        mode: u32,
    },
    /// Not exactly 32 bytes.
    #[error(
        "mavlink.signing_key_file {path}: {len} bytes, a MAVLink 2 signing key is exactly {KEY_LEN}"
    )]
    Length {
        /// The path.
        path: String,
        /// Its length (or more, if it is longer than we read).
        len: usize,
    },
}

/// A MAVLink 2 signing key.
#[derive(Clone, PartialEq, Eq)]
pub struct SigningKey([u8; KEY_LEN]);

impl core::fmt::Debug for SigningKey {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        // Never print the secret.
        f.write_str("SigningKey(..)")
    }
}

impl SigningKey {
    /// A key from its bytes.
    pub fn from_bytes(bytes: [u8; KEY_LEN]) -> Self {
        Self(bytes)
    }

    /// Reads a key file: refused unless it is a regular file (opened without blocking: a FIFO
    /// or a device is refused at once, see `husky_config::fsio`), exactly 32 bytes long and
    /// `mode & 0o077 == 0`. The length reported for a wrong size is the file's own.
    pub fn from_file(path: &Path) -> Result<Self, SigningError> {
        use husky_config::fsio::{FileError, open_regular, read_bounded};
        let p = || path.display().to_string();
        let io = |source| SigningError::Io { path: p(), source };
        let (file, meta) = open_regular(path, true).map_err(|e| match e {
            FileError::Io(e) => io(e),
            other => io(std::io::Error::other(other.to_string())),
        })?;
        let mode = meta.permissions().mode() & 0o777;
        if mode & 0o077 != 0 {
            return Err(SigningError::Permissions { path: p(), mode });
        }
        let length = |len: u64| SigningError::Length {
            path: p(),
            len: usize::try_from(len).unwrap_or(usize::MAX),
        };
        if meta.len() != KEY_LEN as u64 {
            return Err(length(meta.len()));
        }
        // Bounded: a file that grew since fstat is refused without reading it all.
        let buf = read_bounded(file, KEY_LEN as u64).map_err(|e| match e {
            FileError::TooLarge { len, .. } => length(len),
            FileError::Io(e) => io(e),
            other => io(std::io::Error::other(other.to_string())),
        })?;
        if buf.len() != KEY_LEN {
            return Err(length(buf.len() as u64));
        }
        let mut key = [0u8; KEY_LEN];
        key.copy_from_slice(&buf);
        Ok(Self(key))
    }

    fn signature(&self, frame: &[u8]) -> [u8; 6] {
        // `frame` is a complete signed frame; mavlink's raw type computes the hash over it.
        let mut raw = MAVLinkV2MessageRaw::new();
        let n = frame.len().min(raw.as_slice().len());
        raw.as_mut_slice()[..n].copy_from_slice(&frame[..n]);
        let mut sig = [0u8; 6];
        raw.calculate_signature(&self.0, &mut sig);
        sig
    }
}

/// The signing clock now: 10 us units since 2015-01-01 UTC (0 if the wall clock is before 2015).
pub fn signing_timestamp_now() -> u64 {
    let us = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map(|d| d.as_micros())
        .unwrap_or(0);
    let since = us.saturating_sub(u128::from(SIGNING_EPOCH_UNIX_S) * 1_000_000) / 10;
    (since as u64) & TIMESTAMP_MASK
}

/// Signs outgoing frames.
#[derive(Debug, Clone)]
pub struct Signer {
    key: SigningKey,
    link_id: u8,
    last: u64,
}

impl Signer {
    /// A signer for `link_id`.
    pub fn new(key: SigningKey, link_id: u8) -> Self {
        Self {
            key,
            link_id,
            last: 0,
        }
    }

    /// Fills the 13 signature bytes at the end of `frame` (a frame serialised with the signed flag).
    /// `clock` is [`signing_timestamp_now`] or a test clock.
    pub fn sign(&mut self, frame: &mut [u8], clock: u64) {
        let n = frame.len();
        if n < SIGNATURE_LEN {
            return;
        }
        // Strictly increasing even if the wall clock stalls or steps back.
        let ts = clock.max(self.last + 1) & TIMESTAMP_MASK;
        self.last = ts;
        frame[n - SIGNATURE_LEN] = self.link_id;
        frame[n - 12..n - 6].copy_from_slice(&ts.to_le_bytes()[..6]);
        let sig = self.key.signature(frame);
        frame[n - 6..].copy_from_slice(&sig);
    }
}

/// Why a signed frame was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Rejection {
    /// The signature does not match the key.
    BadSignature,
    /// The timestamp is not newer than the stream's last one (a replay), or a new stream is too old.
    StaleTimestamp,
}

#[derive(Debug, Clone, Copy, Default)]
struct Stream {
    link_id: u8,
    system: u8,
    component: u8,
    used: bool,
    last: u64,
}

/// Verifies incoming signed frames.
#[derive(Debug, Clone)]
pub struct Verifier {
    key: SigningKey,
    clock: u64,
    streams: [Stream; MAX_STREAMS],
}

impl Verifier {
    /// A verifier with no streams yet.
    pub fn new(key: SigningKey) -> Self {
        Self {
            key,
            clock: 0,
            streams: [Stream::default(); MAX_STREAMS],
        }
    }

    /// Checks a complete signed frame from `system`/`component`. `clock` as for [`Signer::sign`].
    pub fn verify(
        &mut self,
        frame: &[u8],
        system: u8,
        component: u8,
        clock: u64,
    ) -> Result<(), Rejection> {
        let n = frame.len();
        if n < SIGNATURE_LEN {
            return Err(Rejection::BadSignature);
        }
        self.clock = self.clock.max(clock);
        let link_id = frame[n - SIGNATURE_LEN];
        let mut ts_bytes = [0u8; 8];
        ts_bytes[..6].copy_from_slice(&frame[n - 12..n - 6]);
        let ts = u64::from_le_bytes(ts_bytes);
        let slot = self.streams.iter().position(|s| {
            s.used && s.link_id == link_id && s.system == system && s.component == component
        });
        match slot {
            Some(i) if ts <= self.streams[i].last => return Err(Rejection::StaleTimestamp),
            None if ts + NEW_STREAM_MAX_AGE < self.clock => return Err(Rejection::StaleTimestamp),
            _ => {}
        }
        if self.key.signature(frame) != frame[n - 6..] {
            return Err(Rejection::BadSignature);
        }
        // Only a verified frame may advance a stream (else a forged timestamp could block it).
        let i = slot.unwrap_or_else(|| {
            self.streams
                .iter()
                .position(|s| !s.used)
                // Table full: forget the stream that was quiet longest.
                .unwrap_or_else(|| self.oldest_stream())
        });
        self.streams[i] = Stream {
            link_id,
            system,
            component,
            used: true,
            last: ts,
        };
        self.clock = self.clock.max(ts);
        Ok(())
    }

    fn oldest_stream(&self) -> usize {
        let mut best = 0;
        for (i, s) in self.streams.iter().enumerate() {
            if s.last < self.streams[best].last {
                best = i;
            }
        }
        best
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    fn key_file(dir: &Path, name: &str, bytes: &[u8], mode: u32) -> std::path::PathBuf {
        let path = dir.join(name);
        let mut f = std::fs::File::create(&path).unwrap();
        f.write_all(bytes).unwrap();
        std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        path
    }

    fn tmp_dir(tag: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!(
            "husky-mavlink-signing-{tag}-{}",
            std::process::id()
        ));
        std::fs::create_dir_all(&d).unwrap();
        d
    }

    #[test]
    fn key_file_readable_by_others_is_refused() {
        let d = tmp_dir("perm");
        let p = key_file(&d, "k", &[7u8; 32], 0o644);
        assert!(matches!(
            SigningKey::from_file(&p),
            Err(SigningError::Permissions { mode: 0o644, .. })
        ));
        let p = key_file(&d, "k2", &[7u8; 32], 0o640);
        assert!(matches!(
            SigningKey::from_file(&p),
            Err(SigningError::Permissions { .. })
        ));
        let p = key_file(&d, "k3", &[7u8; 32], 0o600);
        assert_eq!(
            SigningKey::from_file(&p).unwrap(),
            SigningKey::from_bytes([7u8; 32])
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn key_file_of_wrong_length_is_refused() {
        let d = tmp_dir("len");
        for len in [0usize, 31, 33, 64] {
            let p = key_file(&d, &format!("k{len}"), &vec![1u8; len], 0o600);
            match SigningKey::from_file(&p) {
                // The file's own length, not how far a read got (a 64-byte key was "33 bytes").
                Err(SigningError::Length { len: got, .. }) => assert_eq!(got, len),
                other => panic!("{len} bytes: {other:?}"),
            }
        }
        assert!(matches!(
            SigningKey::from_file(&d.join("missing")),
            Err(SigningError::Io { .. })
        ));
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn a_fifo_or_a_device_as_key_file_is_refused_at_once() {
        let d = tmp_dir("fifo");
        let fifo = d.join("fifo");
        husky_os::fs::make_fifo(&fifo, 0o600).unwrap();
        // Opening a FIFO without a writer blocked here before (open(2) without O_NONBLOCK).
        let e = SigningKey::from_file(&fifo).unwrap_err().to_string();
        assert!(e.contains("a FIFO, not a regular file"), "{e}");
        let e = SigningKey::from_file(Path::new("/dev/zero"))
            .unwrap_err()
            .to_string();
        assert!(e.contains("a character device"), "{e}");
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn the_error_names_the_file_and_never_shows_the_key() {
        let d = tmp_dir("msg");
        let p = key_file(&d, "k", &[0x5Au8; 32], 0o604);
        let e = SigningKey::from_file(&p).unwrap_err().to_string();
        assert!(
            e.contains("mavlink.signing_key_file") && e.contains("0604"),
            "{e}"
        );
        assert_eq!(
            format!("{:?}", SigningKey::from_bytes([0x5A; 32])),
            "SigningKey(..)"
        );
        std::fs::remove_dir_all(&d).unwrap();
    }

    #[test]
    fn timestamps_increase_even_when_the_clock_stalls() {
        let mut s = Signer::new(SigningKey::from_bytes([1; 32]), 3);
        let mut f1 = [0u8; 40];
        let mut f2 = [0u8; 40];
        s.sign(&mut f1, 1000);
        s.sign(&mut f2, 900);
        let ts = |f: &[u8]| u64::from_le_bytes([f[28], f[29], f[30], f[31], f[32], f[33], 0, 0]);
        assert_eq!(ts(&f1), 1000);
        assert_eq!(ts(&f2), 1001);
        assert_eq!(f1[27], 3);
    }

    #[test]
    fn the_clock_is_after_2024() {
        // 2024-01-01 is 9 years after the signing epoch: 9 * 365 days in 10 us units, at least.
        assert!(signing_timestamp_now() > 9 * 365 * 86_400 * 100_000);
    }
}
