//! `--live`: the Foxglove WebSocket server.

use std::sync::Arc;

use anyhow::Context;

use super::{ChannelSpec, Encoding};

/// The live view: a Foxglove WebSocket server with one channel per recorded channel.
pub(crate) struct Live {
    /// Held for the server's and the channels' lifetime (they only keep a weak reference).
    _context: Arc<foxglove::Context>,
    server: foxglove::WebSocketServerHandle,
    channels: Vec<Arc<foxglove::RawChannel>>,
}

impl Live {
    /// The port it serves.
    pub fn port(&self) -> u16 {
        self.server.port()
    }
    /// Sends one message of `channel` with the file's log time.
    pub fn log(&self, channel: usize, data: &[u8], log_time: u64) {
        self.channels[channel].log_with_meta(
            data,
            foxglove::PartialMetadata {
                log_time: Some(log_time),
            },
        );
    }
    /// Stops the server.
    pub fn stop(self) {
        let _ = self.server.stop();
    }
}

impl std::fmt::Debug for Live {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Live")
            .field("port", &self.server.port())
            .finish_non_exhaustive()
    }
}

pub(crate) fn start_live(
    addr: &str,
    specs: &[ChannelSpec],
    encoding: Encoding,
) -> anyhow::Result<Live> {
    let (host, port) = addr
        .rsplit_once(':')
        .and_then(|(h, p)| Some((h.trim_matches(['[', ']']), p.parse::<u16>().ok()?)))
        .with_context(|| format!("--live {addr:?}: expected HOST:PORT"))?;
    let ctx = foxglove::Context::new();
    let mut channels = Vec::with_capacity(specs.len());
    for s in specs {
        let schema = foxglove::Schema::new(
            encoding.schema_name(s.kind),
            encoding.schema_encoding(),
            encoding.schema_data(s.kind),
        );
        let ch = ctx
            .channel_builder(s.topic.as_str())
            .message_encoding(encoding.message_encoding())
            .schema(schema)
            .build_raw()
            .with_context(|| format!("live channel {}", s.topic))?;
        channels.push(ch);
    }
    let server = foxglove::WebSocketServer::new()
        .name("husky record")
        .context(&ctx)
        .bind(host, port)
        .start_blocking()
        .with_context(|| format!("cannot serve the live view on {addr}"))?;
    Ok(Live {
        _context: ctx,
        server,
        channels,
    })
}
