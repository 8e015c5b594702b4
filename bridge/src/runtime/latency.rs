//! Telemetry-to-setpoint latency inside the bridge (docs/performance.md, "At scale").
//!
//! A UDP link remembers the instant its last pose datagram (ATTITUDE 30, LOCAL_POSITION_NED 32
//! or GLOBAL_POSITION_INT 33) came out of `recv_from`; when it next puts a setpoint on the wire
//! (RC_CHANNELS_OVERRIDE 70, MANUAL_CONTROL 69, SET_POSITION_TARGET_LOCAL_NED 84), the time since
//! then is one sample. The law runs once per pose, so that is datagram in to datagram out for
//! the pose that completed the boat's inputs. Samples go into a fixed log-linear histogram of
//! atomics (no allocation, no lock on the hot path; under 1 % relative error).

use std::fmt::Write as _;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// The instant a link's last pose datagram was received, until a setpoint takes it: written
/// by the link's task, taken by whoever sends the setpoint (the link task, or a boat task
/// sending on the socket directly). Lock-free, so both may run on different threads.
#[derive(Debug)]
pub struct PoseMark {
    base: std::time::Instant,
    /// Nanoseconds after `base`, plus one; 0: no pose waiting.
    at_ns: AtomicU64,
}

impl Default for PoseMark {
    fn default() -> Self {
        Self {
            base: std::time::Instant::now(),
            at_ns: AtomicU64::new(0),
        }
    }
}

impl PoseMark {
    /// A pose datagram came in at `now`.
    pub fn mark(&self, now: std::time::Instant) {
        let ns = now.saturating_duration_since(self.base).as_nanos() as u64;
        self.at_ns.store(ns + 1, Ordering::Relaxed);
    }

    /// A setpoint went out: the time since the pose it answers, if one was waiting.
    pub fn take(&self) -> Option<Duration> {
        match self.at_ns.swap(0, Ordering::Relaxed) {
            0 => None,
            ns => Some(
                self.base
                    .elapsed()
                    .saturating_sub(Duration::from_nanos(ns - 1)),
            ),
        }
    }
}

/// Resolution of the linear part (ns).
const UNIT_NS: u64 = 100;
/// Sub-buckets per octave past the linear part.
const SUB: u64 = 128;
/// Linear buckets (0 .. 2 SUB units).
const LINEAR: u64 = 2 * SUB;
/// Octaves kept (a 64-bit value past the linear part).
const OCTAVES: u64 = 56;

/// A histogram of latencies shared by every link.
#[derive(Debug)]
pub struct Latency {
    buckets: Box<[AtomicU64]>,
    count: AtomicU64,
    sum_ns: AtomicU64,
    max_ns: AtomicU64,
}

impl Default for Latency {
    fn default() -> Self {
        Self {
            buckets: (0..LINEAR + OCTAVES * SUB)
                .map(|_| AtomicU64::new(0))
                .collect(),
            count: AtomicU64::new(0),
            sum_ns: AtomicU64::new(0),
            max_ns: AtomicU64::new(0),
        }
    }
}

fn index(ns: u64) -> usize {
    let x = ns / UNIT_NS;
    if x < LINEAR {
        return x as usize;
    }
    let msb = 63 - u64::from(x.leading_zeros());
    let shift = msb - 7; // x >> shift is in SUB..2 SUB
    let octave = msb - 8; // 0 for x in LINEAR..2 LINEAR
    (LINEAR + octave * SUB + ((x >> shift) - SUB)).min(LINEAR + OCTAVES * SUB - 1) as usize
}

/// Lower edge (ns) of bucket `i`.
fn lower_ns(i: usize) -> u64 {
    let i = i as u64;
    if i < LINEAR {
        return i * UNIT_NS;
    }
    let octave = (i - LINEAR) / SUB;
    let sub = (i - LINEAR) % SUB;
    ((SUB + sub) << (octave + 1)) * UNIT_NS
}

/// Summary of the samples (microseconds).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct LatencySummary {
    /// Number of samples.
    pub samples: u64,
    /// Mean (us).
    pub mean_us: f64,
    /// Median (us, lower edge of its bucket).
    pub p50_us: f64,
    /// 90th percentile (us).
    pub p90_us: f64,
    /// 99th percentile (us).
    pub p99_us: f64,
    /// 99.9th percentile (us).
    pub p999_us: f64,
    /// Largest sample (us, exact).
    pub max_us: f64,
}

impl Latency {
    /// Forget every sample (`kill -USR1` on `flotilla run`: the measurement window starts).
    pub fn reset(&self) {
        for b in self.buckets.iter() {
            b.store(0, Ordering::Relaxed);
        }
        self.count.store(0, Ordering::Relaxed);
        self.sum_ns.store(0, Ordering::Relaxed);
        self.max_ns.store(0, Ordering::Relaxed);
    }

    /// Add one sample.
    pub fn record(&self, d: Duration) {
        let ns = u64::try_from(d.as_nanos()).unwrap_or(u64::MAX);
        self.buckets[index(ns)].fetch_add(1, Ordering::Relaxed);
        self.count.fetch_add(1, Ordering::Relaxed);
        self.sum_ns.fetch_add(ns, Ordering::Relaxed);
        self.max_ns.fetch_max(ns, Ordering::Relaxed);
    }

    /// The value (ns, bucket's lower edge) below which a fraction `q` of the samples lie.
    fn quantile_ns(&self, q: f64, count: u64) -> u64 {
        let rank = ((q * count as f64).ceil() as u64).max(1);
        let mut seen = 0;
        for (i, b) in self.buckets.iter().enumerate() {
            seen += b.load(Ordering::Relaxed);
            if seen >= rank {
                return lower_ns(i);
            }
        }
        self.max_ns.load(Ordering::Relaxed)
    }

    /// Percentiles so far.
    #[must_use]
    pub fn summary(&self) -> LatencySummary {
        let n = self.count.load(Ordering::Relaxed);
        let us = |ns: u64| ns as f64 / 1000.0;
        if n == 0 {
            return LatencySummary {
                samples: 0,
                mean_us: f64::NAN,
                p50_us: f64::NAN,
                p90_us: f64::NAN,
                p99_us: f64::NAN,
                p999_us: f64::NAN,
                max_us: f64::NAN,
            };
        }
        LatencySummary {
            samples: n,
            mean_us: us(self.sum_ns.load(Ordering::Relaxed)) / n as f64,
            p50_us: us(self.quantile_ns(0.5, n)),
            p90_us: us(self.quantile_ns(0.9, n)),
            p99_us: us(self.quantile_ns(0.99, n)),
            p999_us: us(self.quantile_ns(0.999, n)),
            max_us: us(self.max_ns.load(Ordering::Relaxed)),
        }
    }

    /// The summary as JSON plus the non-empty buckets (`[lower_us, count]`).
    #[must_use]
    pub fn report_json(&self) -> String {
        let s = self.summary();
        let mut buckets = String::new();
        for (i, b) in self.buckets.iter().enumerate() {
            let c = b.load(Ordering::Relaxed);
            if c > 0 {
                let sep = if buckets.is_empty() { "" } else { ", " };
                let _ = write!(buckets, "{sep}[{}, {c}]", lower_ns(i) as f64 / 1000.0);
            }
        }
        let summary = serde_json::to_string_pretty(&s).unwrap_or_default();
        format!(
            "{{\n  \"what\": \"pose datagram received -> setpoint datagram sent, per UDP link\",\n  \
             \"summary\": {summary},\n  \"buckets_us\": [{buckets}]\n}}\n"
        )
    }
}

/// The message id of one encoded frame (MAVLink 1 or 2), if it is one.
#[must_use]
pub fn frame_msgid(bytes: &[u8]) -> Option<u32> {
    match bytes.first()? {
        0xFD if bytes.len() >= 10 => {
            Some(u32::from(bytes[7]) | u32::from(bytes[8]) << 8 | u32::from(bytes[9]) << 16)
        }
        0xFE if bytes.len() >= 6 => Some(u32::from(bytes[5])),
        _ => None,
    }
}

/// Pose messages (the law runs once per pose).
#[must_use]
pub fn is_pose(msgid: u32) -> bool {
    matches!(msgid, 30 | 32 | 33)
}

/// Setpoint messages (every output profile's).
#[must_use]
pub fn is_setpoint(msgid: u32) -> bool {
    matches!(msgid, 69 | 70 | 84)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_pose_mark_is_taken_once() {
        let m = PoseMark::default();
        assert_eq!(m.take(), None);
        let t0 = std::time::Instant::now();
        m.mark(t0);
        std::thread::sleep(Duration::from_millis(2));
        let d = m.take().expect("a pose was waiting");
        assert!(
            d >= Duration::from_millis(2) && d < Duration::from_secs(1),
            "{d:?}"
        );
        assert_eq!(m.take(), None, "one setpoint per pose");
    }

    #[test]
    fn buckets_are_monotone_and_tight() {
        let mut last = 0;
        for ns in (0..50_000_000u64).step_by(997) {
            let i = index(ns);
            assert!(i >= last, "index not monotone at {ns}");
            last = i;
            let lo = lower_ns(i);
            assert!(lo <= ns, "{lo} > {ns}");
            assert!(
                ns - lo <= UNIT_NS + ns / 128,
                "bucket of {ns} starts at {lo}"
            );
        }
    }

    #[test]
    fn percentiles_of_known_samples() {
        let l = Latency::default();
        for us in 1..=1000u64 {
            l.record(Duration::from_micros(us));
        }
        let s = l.summary();
        assert_eq!(s.samples, 1000);
        assert!((s.p50_us - 500.0).abs() <= 4.0, "{s:?}");
        assert!((s.p99_us - 990.0).abs() <= 8.0, "{s:?}");
        assert_eq!(s.max_us, 1000.0);
        assert!((s.mean_us - 500.5).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn msgid_of_v1_and_v2_frames() {
        assert_eq!(frame_msgid(&[0xFD, 9, 0, 0, 0, 1, 1, 70, 0, 0]), Some(70));
        assert_eq!(frame_msgid(&[0xFE, 9, 0, 1, 1, 33]), Some(33));
        assert_eq!(frame_msgid(&[0x00, 1]), None);
    }
}
