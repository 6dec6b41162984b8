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

/// Runs `open` (which binds a listener on the port it is given) on a free
/// port, and on another when that one was taken between the check and the
/// bind. Another process can always take it: a CI machine may run more than
/// one suite, and Zenoh reports the clash only as text. Gives the opened
/// value and its port, or the last error after eight clashes or at once on
/// any other error.
pub fn on_free_local_port<T, E: std::fmt::Display>(
    mut open: impl FnMut(u16) -> Result<T, E>,
) -> Result<(T, u16), OpenError<E>> {
    let mut tries = 0;
    loop {
        let port = free_local_port().map_err(OpenError::NoPort)?;
        match open(port) {
            Ok(v) => return Ok((v, port)),
            Err(e) if tries < 8 && e.to_string().contains("Address already in use") => tries += 1,
            Err(e) => return Err(OpenError::Open(e)),
        }
    }
}

/// Why [`on_free_local_port`] gave up.
#[derive(Debug)]
pub enum OpenError<E> {
    NoPort(std::io::Error),
    Open(E),
}

impl<E: std::fmt::Display> std::fmt::Display for OpenError<E> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            OpenError::NoPort(e) => write!(f, "no free localhost port between 20000 and 32000: {e}"),
            OpenError::Open(e) => write!(f, "{e}"),
        }
    }
}

impl<E: std::fmt::Debug + std::fmt::Display> std::error::Error for OpenError<E> {}

#[cfg(test)]
mod tests {
    #[test]
    fn ports_are_below_the_ephemeral_range_and_differ_between_calls() {
        let (a, b) = (super::free_local_port().unwrap(), super::free_local_port().unwrap());
        assert!((20_000..32_000).contains(&a) && (20_000..32_000).contains(&b), "{a} {b}");
        assert_ne!(a, b);
    }

    #[test]
    fn a_port_taken_before_the_bind_is_traded_for_another() {
        let mut taken = Vec::new();
        let (listener, port) = super::on_free_local_port(|port| {
            // The first two ports are taken by "someone else" just before the bind.
            if taken.len() < 2 {
                taken.push(std::net::TcpListener::bind(("127.0.0.1", port)).unwrap());
            }
            std::net::TcpListener::bind(("127.0.0.1", port))
        })
        .unwrap();
        assert_eq!(listener.local_addr().unwrap().port(), port);
        assert_eq!(taken.len(), 2);
        assert!(taken.iter().all(|t| t.local_addr().unwrap().port() != port));
    }

    #[test]
    fn another_error_is_given_back_at_once() {
        let mut calls = 0;
        let err = super::on_free_local_port(|_| {
            calls += 1;
            Err::<(), _>("certificate missing")
        })
        .unwrap_err();
        assert_eq!((calls, err.to_string()), (1, "certificate missing".to_string()));
    }
}
