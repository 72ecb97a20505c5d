//! Token buckets, the rate limits every role applies to its callers: per actor (the
//! orchestrator's control calls) and per peer address (registrations at the orchestrator,
//! weight fetches and trajectory streams at the learner).

use std::collections::HashMap;
use std::net::IpAddr;
use std::time::{Duration, Instant};

/// A token bucket: `allowance` calls now, refilled at `rate` per second up to `burst`.
#[derive(Clone, Copy, Debug)]
pub struct Bucket {
    allowance: f64,
    refilled: Instant,
}

impl Bucket {
    pub fn full(burst: f64) -> Self {
        Self { allowance: burst, refilled: Instant::now() }
    }

    /// Takes one call if the bucket has one.
    pub fn take(&mut self, burst: f64, rate: f64) -> bool {
        let now = Instant::now();
        self.allowance = (self.allowance + (now - self.refilled).as_secs_f64() * rate).min(burst);
        self.refilled = now;
        if self.allowance < 1.0 {
            return false;
        }
        self.allowance -= 1.0;
        true
    }

    /// Whether the bucket would be full now (nothing lost by forgetting it).
    fn is_full(&self, burst: f64, rate: f64) -> bool {
        self.allowance + self.refilled.elapsed().as_secs_f64() * rate >= burst
    }

    /// As if `by` had passed since the last call (tests of the refill).
    pub fn rewind(&mut self, by: Duration) {
        self.refilled = self.refilled.checked_sub(by).unwrap_or(self.refilled);
    }
}

/// Peers whose allowance is tracked; beyond it the full (idle) ones are forgotten.
const MAX_TRACKED_PEERS: usize = 4096;

/// One bucket per peer address, created full on a peer's first call.
#[derive(Debug)]
pub struct PeerBuckets {
    burst: f64,
    rate: f64,
    peers: HashMap<IpAddr, Bucket>,
}

impl PeerBuckets {
    /// `burst` calls at once from a peer, then `rate` per second.
    pub fn new(burst: f64, rate: f64) -> Self {
        Self { burst, rate, peers: HashMap::new() }
    }

    /// Whether `peer` may make a call now (and takes it).
    pub fn admit(&mut self, peer: IpAddr) -> bool {
        if self.peers.len() >= MAX_TRACKED_PEERS {
            let (burst, rate) = (self.burst, self.rate);
            self.peers.retain(|_, b| !b.is_full(burst, rate));
        }
        self.peers.entry(peer).or_insert_with(|| Bucket::full(self.burst)).take(self.burst, self.rate)
    }

    /// The bucket of `peer`, if it has called (tests of the refill).
    pub fn bucket_mut(&mut self, peer: IpAddr) -> Option<&mut Bucket> {
        self.peers.get_mut(&peer)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A burst of 3, then refused; another peer is not limited; after 1/rate s one more call.
    #[test]
    fn each_peer_has_its_own_burst_and_refill() {
        let mut buckets = PeerBuckets::new(3.0, 2.0);
        let (a, b): (IpAddr, IpAddr) = ([10, 0, 0, 1].into(), [10, 0, 0, 2].into());
        assert!((0..3).all(|_| buckets.admit(a)));
        assert!(!buckets.admit(a), "the fourth call of the burst");
        assert!(buckets.admit(b), "another peer");
        if let Some(bucket) = buckets.bucket_mut(a) {
            bucket.rewind(Duration::from_millis(500));
        }
        assert!(buckets.admit(a), "refilled at 2/s");
        assert!(!buckets.admit(a));
    }

    /// Past the tracking bound the idle peers are forgotten, the busy ones kept.
    #[test]
    fn idle_peers_are_forgotten_past_the_bound() {
        let mut buckets = PeerBuckets::new(2.0, 1.0);
        let busy: IpAddr = [192, 168, 0, 1].into();
        assert!(buckets.admit(busy) && buckets.admit(busy));
        for i in 0..MAX_TRACKED_PEERS as u32 {
            let peer: IpAddr = std::net::Ipv4Addr::from(0x0a00_0000 + i).into();
            buckets.admit(peer);
            if let Some(bucket) = buckets.bucket_mut(peer) {
                bucket.rewind(Duration::from_secs(10)); // full again
            }
        }
        assert!(buckets.admit([172, 16, 0, 1].into()));
        assert!(buckets.peers.len() < 16, "{} peers still tracked", buckets.peers.len());
        assert!(!buckets.admit(busy), "the busy peer's spent allowance was kept");
    }
}
