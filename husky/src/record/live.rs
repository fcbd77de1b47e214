//! `--live`: the Foxglove WebSocket server.

use std::sync::Arc;

use anyhow::Context;

use foxglove::Encode;
use foxglove::messages::{FrameTransform, SceneUpdate};
use prost::Message as _;

use super::viz::{SCENE_TOPIC, TF_TOPIC, Viz};
use super::{ChannelSpec, Encoding, Item};

/// The live view: a Foxglove WebSocket server with one channel per recorded channel, each
/// sent at most at its rate limit (`record.live_max_hz`, `record.live_channel_hz`).
pub(crate) struct Live {
    /// Held for the server's and the channels' lifetime (they only keep a weak reference).
    _context: Arc<foxglove::Context>,
    server: foxglove::WebSocketServerHandle,
    channels: Vec<Arc<foxglove::RawChannel>>,
    /// Per channel: the shortest interval between two messages sent, ns (0: every one), and
    /// the log time before which the next one is dropped.
    interval_ns: Vec<u64>,
    next_ns: Vec<u64>,
    /// The 3D channels (protobuf encodings), at the file's rate ([`super::viz::VIZ_HZ`]).
    viz: Option<LiveViz>,
}

/// The 3D channels of the live view, as in the file ([`super::viz`]).
struct LiveViz {
    viz: Viz,
    transform: Arc<foxglove::RawChannel>,
    scene: Arc<foxglove::RawChannel>,
}

/// The live view's message interval of `limit_hz` (0: none), ns.
pub(crate) fn interval_ns(limit_hz: f64) -> u64 {
    if limit_hz > 0.0 {
        (1e9 / limit_hz).round() as u64
    } else {
        0
    }
}

/// Whether a message at `log_time` goes out under an interval of `interval` ns, `next` being
/// the earliest time the next one may (updated when it goes).
pub(crate) fn admit(next: &mut u64, interval: u64, log_time: u64) -> bool {
    if log_time < *next {
        return false;
    }
    // From the message's own time: a gap does not let a burst through afterwards.
    *next = log_time.saturating_add(interval);
    true
}

impl Live {
    /// The port it serves.
    pub fn port(&self) -> u16 {
        self.server.port()
    }
    /// Whether a message of `channel` at `log_time` would go out now (its rate limit; no
    /// change).
    pub fn wants(&self, channel: usize, log_time: u64) -> bool {
        log_time >= self.next_ns[channel]
    }
    /// Sends one message of `channel` with the file's log time, unless its rate limit drops it.
    pub fn log(&mut self, channel: usize, data: &[u8], log_time: u64) {
        if !admit(
            &mut self.next_ns[channel],
            self.interval_ns[channel],
            log_time,
        ) {
            return;
        }
        self.channels[channel].log_with_meta(
            data,
            foxglove::PartialMetadata {
                log_time: Some(log_time),
            },
        );
    }
    /// Feeds the 3D view with `item`; sends its frame when one is due (at most
    /// [`super::viz::VIZ_HZ`] a second, whatever `record.live_max_hz` says).
    pub fn take(&mut self, item: &Item) {
        let Some(v) = self.viz.as_mut() else {
            return;
        };
        let Some(f) = v.viz.take(&item.msg, item.log_time) else {
            return;
        };
        let meta = foxglove::PartialMetadata {
            log_time: Some(item.log_time),
        };
        v.transform
            .log_with_meta(&f.transform.encode_to_vec(), meta);
        v.scene.log_with_meta(&f.scene.encode_to_vec(), meta);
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
    config: &husky_config::Config,
) -> anyhow::Result<Live> {
    let limits = &config.record;
    let interval_ns = specs
        .iter()
        .map(|s| limits.live_hz(&s.topic).map(interval_ns))
        .collect::<Result<Vec<u64>, String>>()
        .map_err(|e| anyhow::anyhow!("record.live_channel_hz: {e}"))?;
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
    let viz = match encoding {
        Encoding::Json => None,
        Encoding::Protobuf | Encoding::Compact => {
            let channel = |topic: &str, schema: Option<foxglove::Schema>| {
                let s = schema.context("a foxglove message without its schema")?;
                ctx.channel_builder(topic)
                    .message_encoding("protobuf")
                    .schema(s)
                    .build_raw()
                    .with_context(|| format!("live channel {topic}"))
            };
            Some(LiveViz {
                viz: Viz::new(config),
                transform: channel(TF_TOPIC, FrameTransform::get_schema())?,
                scene: channel(SCENE_TOPIC, SceneUpdate::get_schema())?,
            })
        }
    };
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
        next_ns: vec![0; interval_ns.len()],
        interval_ns,
        viz,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_2_khz_stream_under_a_50_hz_limit_keeps_every_40th_message() {
        let iv = interval_ns(50.0);
        assert_eq!(iv, 20_000_000);
        let mut next = 0;
        let kept: Vec<u64> = (0..4000u64)
            .map(|k| k * 500_000)
            .filter(|&t| admit(&mut next, iv, t))
            .collect();
        // 2 s of 2 kHz: 100 messages, 20 ms apart.
        assert_eq!(kept.len(), 100);
        assert!(kept.windows(2).all(|w| w[1] - w[0] == 20_000_000));
        // No limit: all of them.
        let mut next = 0;
        assert!((0..100).all(|k| admit(&mut next, interval_ns(0.0), k)));
    }
}
