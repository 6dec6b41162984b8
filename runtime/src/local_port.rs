//! A localhost TCP port to listen on, for tests and benchmarks that bring
//! up two bridges in one machine.

use std::sync::atomic::{AtomicU32, Ordering};

/// A port free now, below Linux's ephemeral range (32768 and up): an
/// outgoing connection, which takes its local port from that range, cannot
/// take it between this call and the listener's bind (asking the kernel for
/// port 0 and closing it leaves exactly that race). Each call in a process
/// tries another port.
pub fn free_local_port() -> std::io::Result<u16> {
    static NEXT: AtomicU32 = AtomicU32::new(0);
    let base = std::process::id().wrapping_mul(2_654_435_761);
    let mut last = None;
    for _ in 0..1000 {
        let n = NEXT.fetch_add(1, Ordering::Relaxed);
        let port = 20_000 + (base.wrapping_add(n.wrapping_mul(7_919)) % 12_000) as u16;
        match std::net::TcpListener::bind(("127.0.0.1", port)) {
            Ok(_) => return Ok(port),
            Err(e) => last = Some(e),
        }
    }
    Err(last.expect("tried at least once"))
}

#[cfg(test)]
mod tests {
    #[test]
    fn ports_are_below_the_ephemeral_range_and_differ_between_calls() {
        let (a, b) = (super::free_local_port().unwrap(), super::free_local_port().unwrap());
        assert!((20_000..32_000).contains(&a) && (20_000..32_000).contains(&b), "{a} {b}");
        assert_ne!(a, b);
    }
}
