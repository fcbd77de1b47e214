//! Every way out of `husky can-driver` stops the drives, a panic included: the buses of the
//! process register here, and a panic hook asks each to stop and waits for its exit sequence
//! (quick stop, disable, NMT pre-operational), sending the frames itself for a bus whose own
//! thread panicked. The release profile aborts on panic, so no unwinding is relied on.

use std::sync::Arc;
use std::time::Duration;

use crate::bus_config::BusConfig;
use crate::runner::{BusShared, BusSnapshot, open_transport};

/// The buses the panic hook stops: each bus's shared slots and configuration.
static PANIC_EXIT: std::sync::Mutex<Vec<(Arc<BusShared>, BusConfig)>> =
    std::sync::Mutex::new(Vec::new());

/// Registers a running bus with the panic hook (see [`install_panic_exit`]).
pub fn register_panic_exit(shared: &Arc<BusShared>, cfg: &BusConfig) {
    let mut v = PANIC_EXIT.lock().unwrap_or_else(|p| p.into_inner());
    v.push((Arc::clone(shared), cfg.clone()));
}

/// Removes every registered bus (the process is done with them).
pub fn clear_panic_exit() {
    PANIC_EXIT.lock().unwrap_or_else(|p| p.into_inner()).clear();
}

/// Installs (once) a panic hook that, before the previous hook runs (and before an abort in
/// the release profile): asks every registered bus to stop, sends the quick stop, disable and
/// NMT pre-operational frames itself for a bus whose own thread panicked
/// ([`emergency_stop`]), and waits for the other buses' exit sequences, at most their
/// `exit_timeout_ms` and 200 ms.
pub fn install_panic_exit() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            stop_registered_buses();
            previous(info);
        }));
    });
}

fn stop_registered_buses() {
    let buses: Vec<(Arc<BusShared>, BusConfig)> = match PANIC_EXIT.try_lock() {
        Ok(v) => v.clone(),
        Err(std::sync::TryLockError::Poisoned(p)) => p.into_inner().clone(),
        Err(std::sync::TryLockError::WouldBlock) => return,
    };
    let me = std::thread::current().id();
    for (shared, _) in &buses {
        shared.request_stop();
    }
    for (shared, cfg) in &buses {
        if shared.thread() == Some(me) && !shared.exit_done() {
            emergency_stop(cfg, shared);
        }
    }
    let wait = buses
        .iter()
        .map(|(_, c)| Duration::from_millis(u64::from(c.exit_timeout_ms) + 200))
        .max()
        .unwrap_or_default();
    let t0 = std::time::Instant::now();
    while t0.elapsed() < wait
        && buses
            .iter()
            .any(|(s, _)| s.thread() != Some(me) && s.thread().is_some() && !s.exit_done())
    {
        std::thread::sleep(Duration::from_millis(1));
    }
}

/// The exit frames of a bus whose master cannot run any more (its thread panicked), sent on a
/// transport of its own without waiting for answers: per drive RPDO1 quick stop (target = the
/// last actual position the bus published), SYNC, one cycle, RPDO1 disable voltage, SYNC, one
/// cycle, NMT enter pre-operational. If this fails too, the drives' heartbeat consumers fault
/// them `can.heartbeat_consumer_ms` after the master's last heartbeat.
pub fn emergency_stop(cfg: &BusConfig, shared: &BusShared) {
    let Ok(mut t) = open_transport(cfg) else {
        return;
    };
    let period = Duration::from_micros(u64::from(cfg.period_us()));
    // Without the last positions (their lock is held) no RPDO: NMT and the consumers remain.
    let snap = shared.try_snapshot().filter(|s| s.stamp_ns != 0);
    let controlwords: &[u16] = if snap.is_some() {
        &[
            crate::cia402::controlword::QUICK_STOP,
            crate::cia402::controlword::DISABLE_VOLTAGE,
        ]
    } else {
        &[]
    };
    for &cw in controlwords {
        for d in &cfg.drives {
            let rad = snap.map_or(0.0, |s: BusSnapshot| s.joint_state.position[d.joint.get()]);
            let target = d.scaling.rad_to_counts(rad).unwrap_or(0).to_le_bytes();
            let w = cw.to_le_bytes();
            let _ = t.send(&crate::frame::CanFrame::from_array(
                crate::frame::CobId::for_node(crate::cia301::RPDO_FUNCTION[0], d.node),
                [w[0], w[1], target[0], target[1], target[2], target[3]],
            ));
        }
        let _ = t.send(&crate::cia301::sync_frame());
        std::thread::sleep(period);
    }
    for d in &cfg.drives {
        let _ = t.send(&crate::cia301::nmt_frame(
            crate::cia301::NmtCommand::EnterPreOperational,
            Some(d.node),
        ));
    }
}
