//! What the benches share: the per-call distribution they print beside criterion's estimates.

/// Prints p50, p99, p99.9 and max of `ns` (per-call times, ns) as one line.
pub fn print_distribution(what: &str, ns: &mut [u64]) {
    ns.sort_unstable();
    let q = |p: f64| ns[((ns.len() - 1) as f64 * p) as usize];
    println!(
        "{what}, {} ticks: p50 {:.2} us, p99 {:.2} us, p99.9 {:.2} us, max {:.2} us",
        ns.len(),
        q(0.5) as f64 / 1e3,
        q(0.99) as f64 / 1e3,
        q(0.999) as f64 / 1e3,
        ns[ns.len() - 1] as f64 / 1e3
    );
}
