//! A recorded swarm trajectory: what the in-process runner logs and what `flotilla demo` can
//! rebuild from telemetry, so that metrics and plots come from the same data either way.

use std::io::{self, Write};

use nalgebra::Vector3;

type Vec3 = Vector3<f64>;

/// One boat at one instant. Frames and units as in `docs/frames-and-units.md`: `eta` earth
/// frame (m, m, rad), `nu` body frame (m/s, m/s, rad/s), forces body frame (N, N, N m).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BoatSample {
    /// True (or measured) pose.
    pub eta: Vec3,
    /// True velocity, when known (simulation).
    pub nu: Option<Vec3>,
    /// The observer's velocity estimate.
    pub nu_hat: Vec3,
    /// Applied force (after saturation).
    pub tau: Vec3,
    /// Commanded force before saturation, when known.
    pub tau_cmd: Option<Vec3>,
    /// First error of Eq. 45.
    pub z1: Vec3,
    /// True lumped function `f` of `Mbar nu_dot = tau - f`, when known (simulation).
    pub f: Option<Vec3>,
    /// The network's estimate `W_hat^T h`.
    pub f_hat: Vec3,
}

/// Samples of every boat at common times, with what is needed to judge them.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    /// Boat names, in order.
    pub names: Vec<String>,
    /// Formation offsets mu (m, m, rad).
    pub offsets: Vec<Vec3>,
    /// Barrier widths k_b (m, m, rad).
    pub k_b: Vec3,
    /// Actuator limits (N, N, N m), the tightest over the boats.
    pub tau_limit: Vec3,
    /// "proposed" or "nadsc".
    pub law: String,
    /// Actuator limits on.
    pub saturated: bool,
    /// RBF network on.
    pub network: bool,
    /// Controller call period (s) of the run that produced it.
    pub step_s: f64,
    /// Sample times (s).
    pub time_s: Vec<f64>,
    /// The leader's pose eta_d at each sample time.
    pub reference: Vec<Vec3>,
    /// `boats[i][k]`: boat i at `time_s[k]`.
    pub boats: Vec<Vec<BoatSample>>,
}

impl Trajectory {
    /// An empty trajectory with room for `capacity` samples per boat (no allocation until
    /// then). The boats' buffers are advised huge pages, with 2 MB of spare room each
    /// (`scenario::huge_pages`): the paper run's 52 MB then take about 2,300-3,200 page faults
    /// as they fill, not 13,800.
    #[allow(clippy::too_many_arguments)]
    pub fn with_capacity(
        names: Vec<String>,
        offsets: Vec<Vec3>,
        k_b: Vec3,
        tau_limit: Vec3,
        law: &str,
        saturated: bool,
        network: bool,
        step_s: f64,
        capacity: usize,
    ) -> Self {
        let n = names.len();
        let boats: Vec<Vec<BoatSample>> = (0..n)
            .map(|_| super::huge_pages::vec_with_capacity(capacity))
            .collect();
        Self {
            names,
            offsets,
            k_b,
            tau_limit,
            law: law.to_owned(),
            saturated,
            network,
            step_s,
            time_s: Vec::with_capacity(capacity),
            reference: Vec::with_capacity(capacity),
            boats,
        }
    }

    /// Number of boats.
    pub fn len(&self) -> usize {
        self.names.len()
    }

    /// Whether it has no boats.
    pub fn is_empty(&self) -> bool {
        self.names.is_empty()
    }

    /// Number of sample times.
    pub fn samples(&self) -> usize {
        self.time_s.len()
    }

    /// Append one instant.
    ///
    /// # Panics
    /// If `samples` does not have one entry per boat.
    pub fn push(&mut self, time_s: f64, eta_d: Vec3, samples: &[BoatSample]) {
        assert_eq!(samples.len(), self.boats.len(), "one sample per boat");
        self.time_s.push(time_s);
        self.reference.push(eta_d);
        for (log, s) in self.boats.iter_mut().zip(samples) {
            log.push(*s);
        }
    }

    /// Tracking error of boat `i` at sample `k`: `eta - eta_d - mu`, heading wrapped.
    pub fn tracking_error(&self, i: usize, k: usize) -> Vec3 {
        let e = self.boats[i][k].eta - self.reference[k] - self.offsets[i];
        Vec3::new(e.x, e.y, wrap_pi(e.z))
    }

    /// Write as CSV: one row per sample time; columns `t_s`, the leader's pose, then per boat
    /// (1-based `bN_`) eta, nu, nu_hat, tau, z1, f, f_hat (empty cells where unknown). The
    /// rows are formatted on every available core ([`Trajectory::write_csv_on`]).
    ///
    /// # Errors
    /// Any write error.
    pub fn write_csv<W: Write>(&self, out: W) -> io::Result<()> {
        let cores = std::thread::available_parallelism().map_or(1, usize::from);
        self.write_csv_on(out, cores)
    }

    /// [`Trajectory::write_csv`] with the rows formatted on `threads` threads (at least one),
    /// a run of rows (about 2 MB of text) each, written in order: the same bytes for any
    /// number of threads. Formatting floats is most of the work (the paper's 400 s give 40,000
    /// rows of 130 numbers, 69 MB).
    ///
    /// # Errors
    /// Any write error.
    pub fn write_csv_on<W: Write>(&self, mut out: W, threads: usize) -> io::Result<()> {
        let threads = threads.max(1);
        let mut head = String::from("t_s,eta_d_x_m,eta_d_y_m,eta_d_psi_rad");
        let groups: [(&str, [&str; 3]); 7] = [
            ("", ["x_m", "y_m", "psi_rad"]),
            ("", ["u_mps", "v_mps", "r_radps"]),
            ("hat_", ["u_mps", "v_mps", "r_radps"]),
            ("tau_", ["u_n", "v_n", "r_nm"]),
            ("z1_", ["x_m", "y_m", "psi_rad"]),
            ("f_", ["u_n", "v_n", "r_nm"]),
            ("f_hat_", ["u_n", "v_n", "r_nm"]),
        ];
        for i in 0..self.len() {
            for (prefix, cols) in &groups {
                for c in cols {
                    head.push_str(&format!(",b{}_{prefix}{c}", i + 1));
                }
            }
        }
        head.push('\n');
        out.write_all(head.as_bytes())?;
        // A row is at most about 16 bytes per number.
        let row_bytes = 16 * (4 + 21 * self.len());
        let run = (CSV_RUN_BYTES / row_bytes).max(1);
        let mut bufs: Vec<Vec<u8>> = vec![Vec::new(); threads];
        let mut k0 = 0;
        while k0 < self.samples() {
            let runs = |t: usize| {
                let lo = (k0 + t * run).min(self.samples());
                lo..(lo + run).min(self.samples())
            };
            let mut result = Ok(());
            std::thread::scope(|scope| {
                let (own, others) = bufs.split_first_mut().expect("at least one buffer");
                let spawned: Vec<_> = others
                    .iter_mut()
                    .enumerate()
                    .filter(|(t, _)| !runs(t + 1).is_empty())
                    .map(|(t, buf)| scope.spawn(move || self.format_rows(runs(t + 1), buf)))
                    .collect();
                result = self.format_rows(runs(0), own);
                for s in spawned {
                    let r = s.join().unwrap_or_else(|e| std::panic::resume_unwind(e));
                    if result.is_ok() {
                        result = r;
                    }
                }
            });
            result?;
            for (t, buf) in bufs.iter().enumerate() {
                if !runs(t).is_empty() {
                    out.write_all(buf)?;
                }
            }
            k0 += threads * run;
        }
        out.flush()
    }

    /// The CSV rows of `rows` into `buf` (cleared first).
    fn format_rows(&self, rows: std::ops::Range<usize>, buf: &mut Vec<u8>) -> io::Result<()> {
        buf.clear();
        let put = |w: &mut Vec<u8>, v: Option<&Vec3>| -> io::Result<()> {
            match v {
                Some(v) => write!(w, ",{:.7e},{:.7e},{:.7e}", v.x, v.y, v.z),
                None => w.write_all(b",,,"),
            }
        };
        for k in rows {
            write!(buf, "{:.6}", self.time_s[k])?;
            put(buf, Some(&self.reference[k]))?;
            for b in &self.boats {
                let s = &b[k];
                put(buf, Some(&s.eta))?;
                put(buf, s.nu.as_ref())?;
                put(buf, Some(&s.nu_hat))?;
                put(buf, Some(&s.tau))?;
                put(buf, Some(&s.z1))?;
                put(buf, s.f.as_ref())?;
                put(buf, Some(&s.f_hat))?;
            }
            buf.push(b'\n');
        }
        Ok(())
    }
}

/// About how much text [`Trajectory::write_csv_on`] formats per thread before it writes.
const CSV_RUN_BYTES: usize = 2 << 20;

/// Wrap an angle to (-pi, pi].
#[inline(always)]
pub fn wrap_pi(a: f64) -> f64 {
    use std::f64::consts::{PI, TAU};
    // Inside one turn `a % TAU` is `a` itself (fmod is exact): `rem_euclid` without its libm
    // call, same operations after it, so the same bits (a heading is inside one turn at every
    // step of a run).
    let w = if a.abs() < TAU {
        if a < 0.0 {
            a + TAU
        } else {
            a
        }
    } else {
        a.rem_euclid(TAU)
    };
    if w > PI {
        w - TAU
    } else {
        w
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `wrap_pi` as it was, with `rem_euclid` for every angle.
    fn wrap_by_rem(a: f64) -> f64 {
        use std::f64::consts::{PI, TAU};
        let w = a.rem_euclid(TAU);
        if w > PI {
            w - TAU
        } else {
            w
        }
    }

    #[test]
    fn wrap_pi_is_rem_euclid_at_the_edges() {
        use std::f64::consts::{PI, TAU};
        let mut angles = vec![0.0, -0.0, f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 1e300];
        for x in [PI, -PI, TAU, -TAU, 2.5 * TAU] {
            angles.extend([x, x.next_up(), x.next_down()]);
        }
        for a in angles {
            assert_eq!(wrap_pi(a).to_bits(), wrap_by_rem(a).to_bits(), "{a}");
        }
    }

    proptest::proptest! {
        #[test]
        fn wrap_pi_is_rem_euclid(a in -30.0f64..30.0) {
            proptest::prop_assert_eq!(wrap_pi(a).to_bits(), wrap_by_rem(a).to_bits());
        }
    }

    /// One boat, `samples` instants, every other one without the simulation-only columns.
    fn trajectory(samples: usize) -> Trajectory {
        let mut t = Trajectory::with_capacity(
            vec!["b1".into()],
            vec![Vec3::new(1.0, 0.0, 0.0)],
            Vec3::new(1.0, 1.0, 0.5),
            Vec3::new(2.0, 2.0, 1.5),
            "proposed",
            true,
            true,
            0.001,
            samples,
        );
        for k in 0..samples {
            let x = k as f64 * 0.37 - 1e3;
            let v = Vec3::new(x, -x / 7.0, 1.0 / (x + 0.5));
            let known = k % 2 == 0;
            let s = BoatSample {
                eta: v,
                nu: known.then_some(v * 2.0),
                nu_hat: v * 3.0,
                tau: v * 4.0,
                tau_cmd: known.then_some(v * 5.0),
                z1: v * 6.0,
                f: known.then_some(v * 7.0),
                f_hat: v * 8.0,
            };
            t.push(k as f64 * 0.01, v * 0.5, &[s]);
        }
        t
    }

    #[test]
    fn csv_is_the_same_bytes_for_any_thread_count() {
        // 12,000 rows of one boat are more than two threads' runs of rows.
        let t = trajectory(12_000);
        let mut one = Vec::new();
        t.write_csv_on(&mut one, 1).unwrap();
        let text = String::from_utf8(one.clone()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 12_001);
        assert!(lines[0].starts_with("t_s,eta_d_x_m,eta_d_y_m,eta_d_psi_rad,b1_x_m,"));
        assert!(lines[0].ends_with(",b1_f_hat_r_nm"));
        assert_eq!(lines[0].split(',').count(), 4 + 21);
        assert!(
            lines[1].starts_with("0.000000,-5.0000000e2,"),
            "{}",
            lines[1]
        );
        assert!(lines[2].contains(",,,"), "{}", lines[2]);
        assert!(lines.iter().all(|l| l.split(',').count() == 25));
        for threads in [0, 2, 3, 7] {
            let mut many = Vec::new();
            t.write_csv_on(&mut many, threads).unwrap();
            assert!(many == one, "{threads} threads wrote other bytes");
        }
        // No rows: the header only.
        let mut empty = Vec::new();
        trajectory(0).write_csv_on(&mut empty, 4).unwrap();
        assert_eq!(empty, lines[0].bytes().chain([b'\n']).collect::<Vec<u8>>());
    }
}
