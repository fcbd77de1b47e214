//! A sans-I/O SDO client for one server node: expedited transfers only (CiA 301 section 7.2.4.3.3
//! and 7.2.4.3.5), one transfer at a time, a timeout per transfer (section 7.2.4.3.17: on a
//! timeout the client aborts with 0x05040000).
//!
//! The client never blocks: a request puts a frame in an [`Outbox`]; the response frame (on
//! 0x580 + node) is handed to [`SdoClient::handle_response`]; [`SdoClient::poll`] reports the
//! timeout.

use core::fmt;

use crate::cia301::{AbortCode, SDO_RX_FUNCTION, Sdo};
use crate::frame::{CobId, NodeId, ObjectIndex, Outbox};

/// Why an SDO transfer failed; every variant names the node and the object.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum SdoError {
    /// The server aborted the transfer.
    #[error("{node}: SDO {op} of {object} aborted by the drive with {code}")]
    Abort {
        /// The server.
        node: NodeId,
        /// The object.
        object: ObjectIndex,
        /// Upload or download.
        op: SdoOp,
        /// Its abort code.
        code: AbortCode,
    },
    /// No response within the timeout.
    #[error("{node}: SDO {op} of {object}: no response within {timeout_ms} ms")]
    Timeout {
        /// The server.
        node: NodeId,
        /// The object.
        object: ObjectIndex,
        /// Upload or download.
        op: SdoOp,
        /// The timeout.
        timeout_ms: u32,
    },
    /// The server answered for another object or with the wrong kind of response.
    #[error("{node}: SDO {op} of {object}: unexpected response {got:02X?}")]
    Unexpected {
        /// The server.
        node: NodeId,
        /// The object asked for.
        object: ObjectIndex,
        /// Upload or download.
        op: SdoOp,
        /// The first four bytes of the response (command specifier, index, sub-index).
        got: [u8; 4],
    },
    /// The server started a segmented upload; this client does expedited transfers only.
    #[error(
        "{node}: SDO upload of {object}: the drive answered with a segmented transfer (not supported)"
    )]
    Segmented {
        /// The server.
        node: NodeId,
        /// The object.
        object: ObjectIndex,
    },
    /// A transfer was started while another one is in progress.
    #[error("{node}: SDO {op} of {object}: another transfer is in progress")]
    Busy {
        /// The server.
        node: NodeId,
        /// The object.
        object: ObjectIndex,
        /// Upload or download.
        op: SdoOp,
    },
}

/// Upload (read) or download (write).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoOp {
    /// Read from the server.
    Upload,
    /// Write to the server.
    Download,
}

impl fmt::Display for SdoOp {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Self::Upload => "upload",
            Self::Download => "download",
        })
    }
}

/// A transfer that completed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SdoDone {
    /// The write was confirmed.
    Downloaded(ObjectIndex),
    /// The value read, zero-extended little-endian, and its length in bytes.
    Uploaded(ObjectIndex, u32, u8),
}

#[derive(Debug, Clone, Copy)]
struct Pending {
    object: ObjectIndex,
    op: SdoOp,
    deadline_ns: u64,
}

/// The SDO client of one node.
#[derive(Debug, Clone)]
pub struct SdoClient {
    node: NodeId,
    timeout_ms: u32,
    pending: Option<Pending>,
}

impl SdoClient {
    /// A client for `node` with a per-transfer timeout.
    pub fn new(node: NodeId, timeout_ms: u32) -> Self {
        Self {
            node,
            timeout_ms,
            pending: None,
        }
    }

    /// True while a transfer waits for its response.
    pub fn is_busy(&self) -> bool {
        self.pending.is_some()
    }

    /// Forgets a transfer in progress (after a node reset).
    pub fn cancel(&mut self) {
        self.pending = None;
    }

    fn request_cob(&self) -> CobId {
        CobId::for_node(SDO_RX_FUNCTION, self.node)
    }

    fn start(&mut self, object: ObjectIndex, op: SdoOp, now_ns: u64) -> Result<(), SdoError> {
        if self.pending.is_some() {
            return Err(SdoError::Busy {
                node: self.node,
                object,
                op,
            });
        }
        self.pending = Some(Pending {
            object,
            op,
            deadline_ns: now_ns.saturating_add(u64::from(self.timeout_ms) * 1_000_000),
        });
        Ok(())
    }

    /// Starts an expedited download of the low `len` (1..=4) bytes of `value`.
    pub fn download(
        &mut self,
        object: ObjectIndex,
        value: u32,
        len: u8,
        now_ns: u64,
        out: &mut Outbox,
    ) -> Result<(), SdoError> {
        self.start(object, SdoOp::Download, now_ns)?;
        let len = len.clamp(1, 4);
        out.push(
            Sdo::DownloadRequest {
                object,
                data: value.to_le_bytes(),
                len,
            }
            .encode(self.request_cob()),
        );
        Ok(())
    }

    /// Starts an upload.
    pub fn upload(
        &mut self,
        object: ObjectIndex,
        now_ns: u64,
        out: &mut Outbox,
    ) -> Result<(), SdoError> {
        self.start(object, SdoOp::Upload, now_ns)?;
        out.push(Sdo::UploadRequest { object }.encode(self.request_cob()));
        Ok(())
    }

    /// Handles a frame received on 0x580 + node. `None` when no transfer was waiting for it.
    pub fn handle_response(
        &mut self,
        data: &[u8],
        out: &mut Outbox,
    ) -> Option<Result<SdoDone, SdoError>> {
        let p = self.pending.take()?;
        let node = self.node;
        let unexpected = || {
            let mut got = [0u8; 4];
            let n = data.len().min(4);
            got[..n].copy_from_slice(&data[..n]);
            SdoError::Unexpected {
                node,
                object: p.object,
                op: p.op,
                got,
            }
        };
        let Some(resp) = Sdo::decode_response(data) else {
            return Some(Err(unexpected()));
        };
        if resp.object() != p.object {
            return Some(Err(unexpected()));
        }
        Some(match (resp, p.op) {
            (Sdo::Abort { code, .. }, op) => Err(SdoError::Abort {
                node,
                object: p.object,
                op,
                code,
            }),
            (Sdo::DownloadResponse { .. }, SdoOp::Download) => Ok(SdoDone::Downloaded(p.object)),
            (Sdo::UploadResponse { data, len, .. }, SdoOp::Upload) => {
                let mut d = data;
                for b in d.iter_mut().skip(len as usize) {
                    *b = 0;
                }
                Ok(SdoDone::Uploaded(p.object, u32::from_le_bytes(d), len))
            }
            (Sdo::UploadSegmented { .. }, SdoOp::Upload) => {
                // The server waits for a segment request; tell it the transfer is over.
                out.push(
                    Sdo::Abort {
                        object: p.object,
                        code: AbortCode::BAD_COMMAND,
                    }
                    .encode(self.request_cob()),
                );
                Err(SdoError::Segmented {
                    node,
                    object: p.object,
                })
            }
            _ => Err(unexpected()),
        })
    }

    /// Checks the timeout: on expiry sends the abort 0x05040000 and reports the error.
    pub fn poll(&mut self, now_ns: u64, out: &mut Outbox) -> Option<SdoError> {
        let p = self.pending?;
        if now_ns < p.deadline_ns {
            return None;
        }
        self.pending = None;
        out.push(
            Sdo::Abort {
                object: p.object,
                code: AbortCode::TIMED_OUT,
            }
            .encode(self.request_cob()),
        );
        Some(SdoError::Timeout {
            node: self.node,
            object: p.object,
            op: p.op,
            timeout_ms: self.timeout_ms,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const HB: ObjectIndex = ObjectIndex::new(0x1017, 0);

    fn client() -> (SdoClient, Outbox) {
        (SdoClient::new(NodeId::new(4).unwrap(), 50), Outbox::new())
    }

    #[test]
    fn second_transfer_while_busy_is_refused() {
        let (mut c, mut o) = client();
        c.download(HB, 100, 2, 0, &mut o).unwrap();
        assert!(matches!(
            c.upload(HB, 0, &mut o),
            Err(SdoError::Busy { .. })
        ));
        assert_eq!(o.len(), 1);
    }

    #[test]
    fn timeout_sends_abort_05040000_and_names_node_and_object() {
        let (mut c, mut o) = client();
        c.upload(HB, 0, &mut o).unwrap();
        assert_eq!(c.poll(49_999_999, &mut o), None);
        let e = c.poll(50_000_000, &mut o).unwrap();
        assert_eq!(
            e.to_string(),
            "node 4: SDO upload of 0x1017:00: no response within 50 ms"
        );
        assert_eq!(
            o.frames()[1].data(),
            &[0x80, 0x17, 0x10, 0x00, 0x00, 0x00, 0x04, 0x05]
        );
        assert!(!c.is_busy());
    }

    #[test]
    fn response_for_another_object_is_an_error() {
        let (mut c, mut o) = client();
        c.download(HB, 100, 2, 0, &mut o).unwrap();
        let r = c
            .handle_response(&[0x60, 0x00, 0x10, 0, 0, 0, 0, 0], &mut o)
            .unwrap();
        assert!(matches!(r, Err(SdoError::Unexpected { .. })), "{r:?}");
    }

    #[test]
    fn upload_masks_bytes_beyond_the_indicated_size() {
        let (mut c, mut o) = client();
        c.upload(HB, 0, &mut o).unwrap();
        let r = c.handle_response(&[0x4B, 0x17, 0x10, 0, 0x64, 0x00, 0xAA, 0xBB], &mut o);
        assert_eq!(r, Some(Ok(SdoDone::Uploaded(HB, 100, 2))));
    }

    #[test]
    fn segmented_upload_is_aborted() {
        let (mut c, mut o) = client();
        c.upload(HB, 0, &mut o).unwrap();
        let r = c
            .handle_response(&[0x41, 0x17, 0x10, 0, 20, 0, 0, 0], &mut o)
            .unwrap();
        assert!(matches!(r, Err(SdoError::Segmented { .. })));
        assert_eq!(o.frames()[1].data()[0], 0x80);
    }

    #[test]
    fn unsolicited_response_is_ignored() {
        let (mut c, mut o) = client();
        assert_eq!(
            c.handle_response(&[0x60, 0x17, 0x10, 0, 0, 0, 0, 0], &mut o),
            None
        );
    }
}
