//! `CLOCK_MONOTONIC`: the clock of every `stamp_ns` in the stack, and the absolute sleep on it.

const NS_PER_S: u64 = 1_000_000_000;

/// `CLOCK_MONOTONIC` now, ns (0 if the clock could not be read, which Linux never does).
pub fn monotonic_ns() -> u64 {
    clock_ns(libc::CLOCK_MONOTONIC)
}

/// `CLOCK_REALTIME` now, ns since the epoch (0 if the clock could not be read).
pub fn realtime_ns() -> u64 {
    clock_ns(libc::CLOCK_REALTIME)
}

/// `clock` now, ns (0 if it could not be read or is before its origin).
fn clock_ns(clock: libc::clockid_t) -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; the clocks asked for always exist on Linux.
    if unsafe { libc::clock_gettime(clock, &mut ts) } != 0 || ts.tv_sec < 0 {
        return 0;
    }
    (ts.tv_sec as u64) * NS_PER_S + ts.tv_nsec as u64
}

/// `CLOCK_REALTIME - CLOCK_MONOTONIC` now, ns: what turns a kernel timestamp (the receive
/// instant of a datagram or a CAN frame, on the real-time clock) into the stack's clock. Read
/// between two monotonic readings and taken at their middle, so it is good to the time of one
/// clock read (tens of nanoseconds); it moves when the real-time clock is set or slewed (NTP),
/// so read it again for each batch of stamps.
pub fn realtime_offset_ns() -> i64 {
    let a = monotonic_ns();
    let r = realtime_ns();
    let b = monotonic_ns();
    r as i64 - (a + (b - a) / 2) as i64
}

/// A `CLOCK_REALTIME` instant `realtime_ns` on `CLOCK_MONOTONIC`, by `offset_ns`
/// ([`realtime_offset_ns`]); 0 for an instant before the monotonic clock's origin.
pub fn realtime_to_monotonic(realtime_ns: u64, offset_ns: i64) -> u64 {
    (i128::from(realtime_ns) - i128::from(offset_ns)).clamp(0, i128::from(u64::MAX)) as u64
}

/// `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` to `deadline_ns`, resumed after signals.
pub fn sleep_until_monotonic(deadline_ns: u64) {
    let ts = libc::timespec {
        tv_sec: (deadline_ns / NS_PER_S) as libc::time_t,
        tv_nsec: (deadline_ns % NS_PER_S) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; the remaining-time pointer may be null with
        // TIMER_ABSTIME. Returns an error number (not errno).
        let r = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                core::ptr::null_mut(),
            )
        };
        // EINTR: a signal (ctrlc's handler) interrupted the sleep; the deadline is absolute, so
        // sleeping again to the same deadline is exact. Anything else (EINVAL) cannot happen for
        // a normalised timespec; returning early is then the safe choice.
        if r != libc::EINTR {
            return;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_monotonic_clock_agrees_with_std_instant_and_the_sleep_reaches_its_deadline() {
        let t0 = monotonic_ns();
        let i0 = std::time::Instant::now();
        std::thread::sleep(std::time::Duration::from_millis(20));
        let dt = monotonic_ns() - t0;
        let di = i0.elapsed().as_nanos() as u64;
        // Both are CLOCK_MONOTONIC: they differ only by the time between the two reads.
        assert!(dt.abs_diff(di) < 5_000_000, "{dt} vs {di}");
        let deadline = monotonic_ns() + 10_000_000;
        sleep_until_monotonic(deadline);
        assert!(monotonic_ns() >= deadline);
        // A deadline in the past returns at once.
        let before = monotonic_ns();
        sleep_until_monotonic(before - 1_000_000);
        assert!(monotonic_ns() - before < 5_000_000);
    }

    #[test]
    fn a_realtime_instant_comes_to_the_monotonic_clock_through_the_offset() {
        let sys = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos() as u64;
        let rt = realtime_ns();
        assert!(rt.abs_diff(sys) < 5_000_000, "{rt} vs SystemTime {sys}");
        let off = realtime_offset_ns();
        let before = monotonic_ns();
        let m = realtime_to_monotonic(realtime_ns(), off);
        let after = monotonic_ns();
        // Good to a few clock reads, unless NTP steps the clock in between (then far off).
        assert!(
            m + 50_000 >= before && m <= after + 50_000,
            "{before} <= {m} <= {after}"
        );
        assert_eq!(realtime_to_monotonic(5, 10), 0);
        assert_eq!(realtime_to_monotonic(15, 10), 5);
        assert_eq!(realtime_to_monotonic(5, -10), 15);
    }
}
