//! The figures `metrics.json` reports, computed sample by sample so that the in-process runner
//! (every step) and a recorded [`Trajectory`] (every logged row) share one definition.
//!
//! Definitions (SI units):
//! - `blf_ratio_max`: max over time, boats and axes of `|z1_l| / k_b_l` (Eq. 45; < 1 inside the
//!   barrier set).
//! - position error: `||(eta - eta_d - mu)_{x,y}||`, the horizontal part only (metres); heading
//!   is judged by the barrier ratio. `pos_err_after_50s_*` take every boat and sample with
//!   `t >= 50 s` (after the leader's first straight leg).
//! - `settle_time_5cm_s`: the first sample time after which every boat's position error stays
//!   below 0.05 m to the end of the run; `null` if it is above at the end.
//! - `vel_est_rms_after_20s`: per axis, the RMS over boats and samples with `t >= 20 s` of
//!   `nu_hat - nu` (m/s, m/s, rad/s); `null` without the true velocity.
//! - `min_separation_m`: the smallest distance between two boats at any sample.

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::trajectory::{BoatSample, Trajectory};

type Vec3 = Vector3<f64>;

/// Position error below which a boat counts as settled (m).
pub const SETTLE_BAND_M: f64 = 0.05;
/// Start of the window of the position-error figures (s).
pub const POS_ERR_FROM_S: f64 = 50.0;
/// Start of the window of the estimate RMS figures (s).
pub const EST_RMS_FROM_S: f64 = 20.0;

/// Per-boat figures.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoatMetrics {
    /// Boat name.
    pub name: String,
    /// Max of `|z1_l| / k_b_l` over time and axes.
    pub blf_ratio_max: f64,
    /// Max horizontal position error for t >= 50 s (m).
    pub pos_err_after_50s_max_m: Option<f64>,
    /// This boat's own settling time to 5 cm (s).
    pub settle_time_5cm_s: Option<f64>,
    /// Max applied |tau| per axis (N, N, N m).
    pub tau_abs_max: [f64; 3],
}

/// Everything in `metrics.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// "proposed" or "nadsc".
    pub law: String,
    /// Actuator limits on.
    pub saturated: bool,
    /// RBF network on.
    pub network: bool,
    /// Number of boats.
    pub boats: usize,
    /// Controller call period (s).
    pub step_s: f64,
    /// Number of instants the figures are computed over.
    pub samples: usize,
    /// Simulated time reached (s).
    pub sim_time_s: f64,
    /// Wall-clock time spent stepping the simulation (s), file output excluded; 0 when
    /// computed from a recording.
    pub wall_time_s: f64,
    /// The instruction set the stepping ran on (`scenario::Isa`: "portable" or "x86-64-v3");
    /// absent when computed from a recording.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stepping_isa: Option<String>,
    /// Whether the run reached its planned duration.
    pub completed: bool,
    /// Why it stopped early (a controller error), if it did.
    pub stop_reason: Option<String>,
    /// Max over time, boats and axes of `|z1_l| / k_b_l`.
    pub blf_ratio_max: f64,
    /// The same at the first sample.
    pub blf_ratio_at_start: f64,
    /// Whether every `|z1_l|` stayed below `k_b_l`.
    pub barrier_kept: bool,
    /// Max applied |tau| per axis over time and boats (N, N, N m).
    pub tau_abs_max: [f64; 3],
    /// The actuator limits (N, N, N m).
    pub tau_limit: [f64; 3],
    /// Max commanded |tau_c| before saturation, when known.
    pub tau_cmd_abs_max: Option<[f64; 3]>,
    /// Max horizontal position error for t >= 50 s over boats (m).
    pub pos_err_after_50s_max_m: Option<f64>,
    /// Mean horizontal position error for t >= 50 s over boats and samples (m).
    pub pos_err_after_50s_mean_m: Option<f64>,
    /// Time after which every boat's horizontal position error stays below 5 cm (s).
    pub settle_time_5cm_s: Option<f64>,
    /// What the position error is: always "x,y (horizontal norm of eta - eta_d - mu)".
    pub pos_err_definition: String,
    /// RMS of `nu_hat - nu` for t >= 20 s per axis (m/s, m/s, rad/s).
    pub vel_est_rms_after_20s: Option<[f64; 3]>,
    /// RMS of `f_hat - f` for t >= 20 s per axis (N, N, N m).
    pub lumped_est_rms_after_20s: Option<[f64; 3]>,
    /// Smallest distance between two boats (m).
    pub min_separation_m: Option<f64>,
    /// Per-boat figures.
    pub per_boat: Vec<BoatMetrics>,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct Rms {
    sum_sq: Vec3,
    count: usize,
    missing: bool,
}

impl Rms {
    fn add(&mut self, est: &Vec3, truth: Option<&Vec3>) {
        match truth {
            Some(t) => {
                self.sum_sq += (est - t).component_mul(&(est - t));
                self.count += 1;
            }
            None => self.missing = true,
        }
    }

    fn merge(&mut self, later: &Rms) {
        self.sum_sq += later.sum_sq;
        self.count += later.count;
        self.missing |= later.missing;
    }

    fn value(&self) -> Option<[f64; 3]> {
        (self.count > 0 && !self.missing).then(|| {
            let v = self.sum_sq / self.count as f64;
            [v.x.sqrt(), v.y.sqrt(), v.z.sqrt()]
        })
    }
}

/// One boat's figures over a run of consecutive instants. Two runs, one after the other,
/// merge into the figures of both ([`BoatAcc::merge`]): a pipeline stage accumulates its own
/// boats over a block of steps and the first stage merges the blocks in order.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BoatAcc {
    samples: usize,
    /// Barrier ratio at the first instant.
    blf_first: f64,
    blf_max: f64,
    tau_abs_max: Vec3,
    tau_cmd_abs_max: Option<Vec3>,
    tau_cmd_missing: bool,
    err_sum: f64,
    err_count: usize,
    err_max: Option<f64>,
    /// Since when the boat has been inside the settling band without a break (`None`: not at
    /// the last instant).
    settled_since: Option<f64>,
    /// Inside the band at every instant of the run.
    settled_throughout: bool,
    vel: Rms,
    lumped: Rms,
}

impl Default for BoatAcc {
    fn default() -> Self {
        Self::new()
    }
}

impl BoatAcc {
    /// Nothing yet.
    pub fn new() -> Self {
        Self {
            samples: 0,
            blf_first: 0.0,
            blf_max: 0.0,
            tau_abs_max: Vec3::zeros(),
            tau_cmd_abs_max: None,
            tau_cmd_missing: false,
            err_sum: 0.0,
            err_count: 0,
            err_max: None,
            settled_since: None,
            settled_throughout: true,
            vel: Rms::default(),
            lumped: Rms::default(),
        }
    }

    /// Add one instant: the leader's pose, the boat's offset, the barrier widths and its sample.
    #[inline(always)]
    pub fn push(&mut self, time_s: f64, eta_d: &Vec3, offset: &Vec3, k_b: &Vec3, s: &BoatSample) {
        let ratio = s.z1.abs().component_div(k_b).max();
        if self.samples == 0 {
            self.blf_first = ratio;
        }
        self.samples += 1;
        self.blf_max = self.blf_max.max(ratio);
        self.tau_abs_max = self.tau_abs_max.sup(&s.tau.abs());
        match s.tau_cmd {
            Some(c) => {
                let c = c.abs();
                self.tau_cmd_abs_max = Some(self.tau_cmd_abs_max.map_or(c, |m| m.sup(&c)));
            }
            None => self.tau_cmd_missing = true,
        }
        let e = s.eta - eta_d - offset;
        // sqrt(x^2 + y^2), not hypot: errors of metres square far inside f64's range, and
        // libm's hypot (guarding against overflow) takes about ten times the instructions.
        let err = (e.x * e.x + e.y * e.y).sqrt();
        if err >= SETTLE_BAND_M || !err.is_finite() {
            self.settled_since = None;
            self.settled_throughout = false;
        } else if self.settled_since.is_none() {
            self.settled_since = Some(time_s);
        }
        if time_s >= POS_ERR_FROM_S {
            self.err_sum += err;
            self.err_count += 1;
            self.err_max = Some(self.err_max.map_or(err, |m| m.max(err)));
        }
        if time_s >= EST_RMS_FROM_S {
            self.vel.add(&s.nu_hat, s.nu.as_ref());
            self.lumped.add(&s.f_hat, s.f.as_ref());
        }
    }

    /// Append `later`, the figures of the instants right after this run's.
    pub fn merge(&mut self, later: &BoatAcc) {
        if later.samples == 0 {
            return;
        }
        if self.samples == 0 {
            *self = *later;
            return;
        }
        self.samples += later.samples;
        self.add_extremes_and_sums(later);
        // Settled through all of `later`: the settled run started here goes on.
        if !(later.settled_throughout && self.settled_since.is_some()) {
            self.settled_since = later.settled_since;
        }
        self.settled_throughout &= later.settled_throughout;
    }

    /// Maxima, sums and counts of `other` added to this one's: the same whether `other` is a
    /// later run of this boat ([`BoatAcc::merge`]) or another boat (the swarm's figures).
    fn add_extremes_and_sums(&mut self, other: &BoatAcc) {
        self.blf_max = self.blf_max.max(other.blf_max);
        self.tau_abs_max = self.tau_abs_max.sup(&other.tau_abs_max);
        self.tau_cmd_abs_max = match (self.tau_cmd_abs_max, other.tau_cmd_abs_max) {
            (Some(a), Some(b)) => Some(a.sup(&b)),
            (a, b) => a.or(b),
        };
        self.tau_cmd_missing |= other.tau_cmd_missing;
        self.err_sum += other.err_sum;
        self.err_count += other.err_count;
        self.err_max = match (self.err_max, other.err_max) {
            (Some(a), Some(b)) => Some(a.max(b)),
            (a, b) => a.or(b),
        };
        self.vel.merge(&other.vel);
        self.lumped.merge(&other.lumped);
    }
}

/// Feeds on samples, one instant at a time; never allocates after construction.
///
/// Per-boat figures are kept per boat ([`BoatAcc`]) and combined at [`MetricsAccumulator::finish`]:
/// sums over boats and instants (the mean error, the RMS figures) are added boat by boat.
#[derive(Debug, Clone)]
pub struct MetricsAccumulator {
    names: Vec<String>,
    offsets: Vec<Vec3>,
    k_b: Vec3,
    tau_limit: Vec3,
    samples: usize,
    last_t: f64,
    min_sep: Option<f64>,
    boats: Vec<BoatAcc>,
    /// Per boat, its x and y at [`ROW_LANES`] instants ([`MetricsAccumulator::push_swarm_rows`]).
    lanes_x: Vec<[f64; ROW_LANES]>,
    lanes_y: Vec<[f64; ROW_LANES]>,
}

/// Instants whose separations [`MetricsAccumulator::push_swarm_rows`] works out side by side
/// (one AVX2 register of f64).
const ROW_LANES: usize = 4;

impl MetricsAccumulator {
    /// For boats with these names and offsets, barrier widths and limits.
    pub fn new(names: Vec<String>, offsets: Vec<Vec3>, k_b: Vec3, tau_limit: Vec3) -> Self {
        let n = names.len();
        Self {
            names,
            offsets,
            k_b,
            tau_limit,
            samples: 0,
            last_t: 0.0,
            min_sep: None,
            boats: vec![BoatAcc::new(); n],
            lanes_x: vec![[0.0; ROW_LANES]; n],
            lanes_y: vec![[0.0; ROW_LANES]; n],
        }
    }

    /// The boats' offsets, in order.
    pub fn offsets(&self) -> &[Vec3] {
        &self.offsets
    }

    /// The barrier widths.
    pub fn k_b(&self) -> &Vec3 {
        &self.k_b
    }

    /// Add one instant: the leader's pose and one sample per boat.
    pub fn push(&mut self, time_s: f64, eta_d: &Vec3, samples: &[BoatSample]) {
        self.push_boats(time_s, eta_d, samples);
        self.push_swarm(time_s, samples, |s| &s.eta);
    }

    /// Add one instant's swarm-wide figures only (the separation, from every boat's pose in
    /// order: `eta(&items[i])` is boat i's); the per-boat figures come separately, through
    /// [`MetricsAccumulator::merge_boat`].
    ///
    /// # Panics
    /// If `items` does not hold one item per boat.
    pub fn push_swarm<T>(&mut self, time_s: f64, items: &[T], eta: impl Fn(&T) -> &Vec3) {
        self.push_swarm_rows(time_s, 1, items, eta);
    }

    /// [`MetricsAccumulator::push_swarm`] for `rows` consecutive instants at once: `items`
    /// holds one row of one item per boat for each instant, in order, and `last_time_s` is
    /// the last one's time. The smallest squared distance over the instants' pairs, then one
    /// square root: sqrt is monotonic and correctly rounded, so this is the smallest of the
    /// distances bit for bit, and the smallest is exact whatever the order it is found in.
    /// `dx^2 + dy^2` is nalgebra's `norm_squared` of the difference (which adds it to zero:
    /// the same for a sum of squares), on plain floats. A pair with a non-finite pose gives
    /// NaN, which the comparison passes over; with no finite pair the instants add nothing to
    /// the separation. Four instants are taken side by side, so that each pair's distances
    /// are one operation for all four.
    ///
    /// # Panics
    /// If `items` does not hold `rows` rows of one item per boat.
    pub fn push_swarm_rows<T>(
        &mut self,
        last_time_s: f64,
        rows: usize,
        items: &[T],
        eta: impl Fn(&T) -> &Vec3,
    ) {
        let n = self.boats.len();
        assert_eq!(items.len(), rows * n, "rows of one item per boat");
        if rows == 0 {
            return;
        }
        self.samples += rows;
        self.last_t = last_time_s;
        let mut min_sq = [f64::INFINITY; ROW_LANES];
        for first in (0..rows).step_by(ROW_LANES) {
            // Lanes past the last row repeat it (the smallest of the same values).
            for l in 0..ROW_LANES {
                let row = &items[(first + l).min(rows - 1) * n..][..n];
                for ((x, y), it) in self.lanes_x.iter_mut().zip(&mut self.lanes_y).zip(row) {
                    let e = eta(it);
                    x[l] = e.x;
                    y[l] = e.y;
                }
            }
            for (i, (ax, ay)) in self.lanes_x.iter().zip(&self.lanes_y).enumerate() {
                for (bx, by) in self.lanes_x[i + 1..].iter().zip(&self.lanes_y[i + 1..]) {
                    for l in 0..ROW_LANES {
                        let (dx, dy) = (ax[l] - bx[l], ay[l] - by[l]);
                        let d_sq = dx * dx + dy * dy;
                        // One comparison (NaN compares false), not `f64::min`'s NaN
                        // handling.
                        if d_sq < min_sq[l] {
                            min_sq[l] = d_sq;
                        }
                    }
                }
            }
        }
        let min_sq = min_sq
            .into_iter()
            .fold(f64::INFINITY, |m, d| if d < m { d } else { m });
        if min_sq < f64::INFINITY {
            let d = min_sq.sqrt();
            self.min_sep = Some(self.min_sep.map_or(d, |m| m.min(d)));
        }
    }

    /// Append `later`, boat `i`'s figures over the instants right after those it has.
    pub fn merge_boat(&mut self, i: usize, later: &BoatAcc) {
        self.boats[i].merge(later);
    }

    /// Add one instant's per-boat figures only (one sample per boat); the swarm-wide ones come
    /// through [`MetricsAccumulator::push_swarm`].
    pub fn push_boats(&mut self, time_s: f64, eta_d: &Vec3, samples: &[BoatSample]) {
        for ((b, s), offset) in self.boats.iter_mut().zip(samples).zip(&self.offsets) {
            b.push(time_s, eta_d, offset, &self.k_b, s);
        }
    }

    /// The figures so far. `law`, switches, step and timings describe the run.
    #[allow(clippy::too_many_arguments)]
    pub fn finish(
        &self,
        law: &str,
        saturated: bool,
        network: bool,
        step_s: f64,
        wall_time_s: f64,
        completed: bool,
        stop_reason: Option<String>,
    ) -> Metrics {
        let arr = |v: Vec3| [v.x, v.y, v.z];
        let mut all = BoatAcc::new();
        let mut blf_at_start: f64 = 0.0;
        let mut settled_since = Some(f64::NEG_INFINITY);
        for b in &self.boats {
            blf_at_start = blf_at_start.max(b.blf_first);
            // The swarm has been settled since the last boat settled.
            settled_since = match (settled_since, b.settled_since) {
                (Some(a), Some(t)) => Some(a.max(t)),
                _ => None,
            };
            all.add_extremes_and_sums(b);
        }
        if self.samples == 0 || self.boats.is_empty() {
            settled_since = None;
        }
        Metrics {
            law: law.to_owned(),
            saturated,
            network,
            boats: self.names.len(),
            step_s,
            samples: self.samples,
            sim_time_s: self.last_t,
            wall_time_s,
            stepping_isa: None,
            completed,
            stop_reason,
            blf_ratio_max: all.blf_max,
            blf_ratio_at_start: blf_at_start,
            barrier_kept: all.blf_max < 1.0,
            tau_abs_max: arr(all.tau_abs_max),
            tau_limit: arr(self.tau_limit),
            tau_cmd_abs_max: if all.tau_cmd_missing {
                None
            } else {
                all.tau_cmd_abs_max.map(arr)
            },
            pos_err_after_50s_max_m: all.err_max,
            pos_err_after_50s_mean_m: (all.err_count > 0)
                .then(|| all.err_sum / all.err_count as f64),
            settle_time_5cm_s: settled_since,
            pos_err_definition: "x,y: horizontal norm of eta - eta_d - mu".to_owned(),
            vel_est_rms_after_20s: all.vel.value(),
            lumped_est_rms_after_20s: all.lumped.value(),
            min_separation_m: self.min_sep,
            per_boat: self
                .names
                .iter()
                .zip(&self.boats)
                .map(|(name, b)| BoatMetrics {
                    name: name.clone(),
                    blf_ratio_max: b.blf_max,
                    pos_err_after_50s_max_m: b.err_max,
                    settle_time_5cm_s: b.settled_since,
                    tau_abs_max: arr(b.tau_abs_max),
                })
                .collect(),
        }
    }
}

impl Trajectory {
    /// The metrics of a recorded trajectory (every logged sample; wall time 0).
    pub fn metrics(&self) -> Metrics {
        let mut acc = MetricsAccumulator::new(
            self.names.clone(),
            self.offsets.clone(),
            self.k_b,
            self.tau_limit,
        );
        let mut row: Vec<BoatSample> = Vec::with_capacity(self.len());
        for k in 0..self.samples() {
            row.clear();
            row.extend(self.boats.iter().map(|b| b[k]));
            acc.push(self.time_s[k], &self.reference[k], &row);
        }
        acc.finish(
            &self.law,
            self.saturated,
            self.network,
            self.step_s,
            0.0,
            true,
            None,
        )
    }
}

/// A figure, or `missing` where the run does not give it ("never" for a settling time,
/// "n/a" where the data is not there).
fn fmt_opt(v: Option<f64>, scale: f64, unit: &str, digits: usize, missing: &str) -> String {
    match v {
        Some(v) => format!("{:.*} {unit}", digits, v * scale),
        None => missing.to_owned(),
    }
}

impl Metrics {
    /// A plain-text table for people; `spec` adds the spec's figures for the paper scenario.
    pub fn summary_table(&self, spec: Option<&SpecFigures>) -> String {
        let vel = |i: usize, scale: f64, unit: &str| {
            fmt_opt(
                self.vel_est_rms_after_20s.map(|v| v[i]),
                scale,
                unit,
                3,
                "n/a (no true velocity)",
            )
        };
        let rows: Vec<(&str, String, Option<&str>)> = vec![
            (
                "law",
                format!(
                    "{} (saturated: {}, network: {})",
                    self.law, self.saturated, self.network
                ),
                None,
            ),
            (
                "simulated / wall time",
                format!("{:.1} s / {:.2} s", self.sim_time_s, self.wall_time_s),
                None,
            ),
            (
                "max |z1|/k_b",
                format!("{:.4}", self.blf_ratio_max),
                spec.map(|s| s.blf),
            ),
            (
                "max |tau| applied (limit)",
                format!(
                    "{:.3}, {:.3}, {:.3} ({}, {}, {})",
                    self.tau_abs_max[0],
                    self.tau_abs_max[1],
                    self.tau_abs_max[2],
                    self.tau_limit[0],
                    self.tau_limit[1],
                    self.tau_limit[2]
                ),
                None,
            ),
            (
                "pos. error after 50 s mean / max",
                format!(
                    "{} / {}",
                    fmt_opt(self.pos_err_after_50s_mean_m, 1e3, "mm", 2, "n/a"),
                    fmt_opt(self.pos_err_after_50s_max_m, 1e3, "mm", 2, "n/a")
                ),
                spec.map(|s| s.pos_err),
            ),
            (
                "settle within 5 cm",
                fmt_opt(self.settle_time_5cm_s, 1.0, "s", 2, "never"),
                spec.map(|s| s.settle),
            ),
            (
                "vel. estimate RMS after 20 s",
                format!(
                    "{}, {}, {}",
                    vel(0, 1e3, "mm/s"),
                    vel(1, 1e3, "mm/s"),
                    vel(2, 1e3, "mrad/s")
                ),
                spec.map(|s| s.vel_rms),
            ),
            (
                "min separation",
                fmt_opt(self.min_separation_m, 1.0, "m", 3, "n/a"),
                spec.map(|_| "1.06 m"),
            ),
        ];
        let mut out = String::new();
        let w = rows.iter().map(|r| r.0.len()).max().unwrap_or(0);
        let wv = rows.iter().map(|r| r.1.len()).max().unwrap_or(0);
        out.push_str(&format!(
            "{:<w$}  {:<wv$}  {}\n",
            "metric",
            "this run",
            if spec.is_some() { "spec" } else { "" }
        ));
        for (name, value, s) in rows {
            out.push_str(&format!("{name:<w$}  {value:<wv$}  {}\n", s.unwrap_or("")));
        }
        if let Some(reason) = &self.stop_reason {
            out.push_str(&format!("STOPPED EARLY: {reason}\n"));
        }
        out
    }
}

/// The spec's figures for one variant of the paper scenario (control-law.md, last table).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SpecFigures {
    /// max |z1|/k_b.
    pub blf: &'static str,
    /// Position error after 50 s, mean / max.
    pub pos_err: &'static str,
    /// Settling time within 5 cm.
    pub settle: &'static str,
    /// Velocity-estimate RMS after 20 s.
    pub vel_rms: &'static str,
}

impl SpecFigures {
    /// The spec's row for a law and its switches, if it has one.
    pub fn for_run(law: &str, saturated: bool, network: bool) -> Option<Self> {
        match (law, saturated, network) {
            ("proposed", true, true) => Some(Self {
                blf: "0.833",
                pos_err: "0.9 / 2.0 mm",
                settle: "6.0 s",
                vel_rms: "2.1 mm/s, 0.36 mm/s, 1.3 mrad/s",
            }),
            ("nadsc", true, true) => Some(Self {
                blf: "0.833",
                pos_err: "7.3 / 130 mm",
                settle: "84.9 s",
                vel_rms: "similar",
            }),
            ("nadsc", false, true) => Some(Self {
                blf: "0.833",
                pos_err: "0.9 / 1.2 mm",
                settle: "1.3 s",
                vel_rms: "-",
            }),
            ("proposed", true, false) => Some(Self {
                blf: "0.833",
                pos_err: "39 / 50 mm",
                settle: "never",
                vel_rms: "89 mm/s, 3.6 mm/s, 34 mrad/s",
            }),
            _ => None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(eta: Vec3, nu_err: f64) -> BoatSample {
        BoatSample {
            eta,
            nu: Some(Vec3::zeros()),
            nu_hat: Vec3::repeat(nu_err),
            tau: Vec3::new(1.0, -2.0, 0.5),
            tau_cmd: Some(Vec3::new(10.0, 0.0, 0.0)),
            z1: Vec3::new(0.3, 0.0, 0.1),
            f: Some(Vec3::zeros()),
            f_hat: Vec3::zeros(),
        }
    }

    /// Two boats on a 1 s grid: boat 2 leaves the 5 cm band at t = 60 s and comes back.
    fn trajectory() -> Trajectory {
        let mut t = Trajectory::with_capacity(
            vec!["a".into(), "b".into()],
            vec![Vec3::new(1.0, 0.0, 0.0), Vec3::new(-1.0, 0.0, 0.0)],
            Vec3::new(0.6, 0.6, 0.2),
            Vec3::new(2.0, 2.0, 1.5),
            "proposed",
            true,
            true,
            0.001,
            101,
        );
        for k in 0..=100 {
            let time = f64::from(k);
            let eta_d = Vec3::new(time * 0.1, 0.0, 0.0);
            let off = if (58..=60).contains(&k) { 0.08 } else { 0.01 };
            let a = sample(eta_d + Vec3::new(1.0, 0.03, 0.0), 0.002);
            let b = sample(eta_d + Vec3::new(-1.0, off, 0.0), 0.002);
            t.push(time, eta_d, &[a, b]);
        }
        t
    }

    #[test]
    fn recorded_trajectory_gives_hand_computed_figures() {
        let m = trajectory().metrics();
        assert_eq!(m.samples, 101);
        assert_eq!(m.sim_time_s, 100.0);
        assert!((m.blf_ratio_max - 0.5).abs() < 1e-12);
        assert_eq!(m.tau_abs_max, [1.0, 2.0, 0.5]);
        // Boat 2 is out of the band at 58-60 s: settled from 61 s on; boat 1 from the start.
        assert_eq!(m.settle_time_5cm_s, Some(61.0));
        assert_eq!(m.per_boat[0].settle_time_5cm_s, Some(0.0));
        assert!((m.pos_err_after_50s_max_m.unwrap() - 0.08).abs() < 1e-12);
        let mean = m.pos_err_after_50s_mean_m.unwrap();
        let expect = (51.0 * 0.03 + 48.0 * 0.01 + 3.0 * 0.08) / 102.0;
        assert!((mean - expect).abs() < 1e-12, "{mean} vs {expect}");
        let rms = m.vel_est_rms_after_20s.unwrap();
        assert!(rms.iter().all(|r| (r - 0.002).abs() < 1e-12));
        assert!((m.min_separation_m.unwrap() - (4.0 + 0.02f64.powi(2)).sqrt()).abs() < 1e-9);
    }

    #[test]
    fn a_run_that_ends_outside_the_band_never_settles() {
        let mut t = trajectory();
        let k = t.samples() - 1;
        t.boats[1][k].eta.y += 1.0;
        assert_eq!(t.metrics().settle_time_5cm_s, None);
    }

    #[test]
    fn without_true_velocity_the_rms_is_unknown() {
        let mut t = trajectory();
        t.boats[0][50].nu = None;
        assert_eq!(t.metrics().vel_est_rms_after_20s, None);
    }

    /// The separation as it was first written: nalgebra's `norm_squared` of every pair's
    /// difference, the smallest through `f64::min`, one square root.
    fn separation_by_nalgebra(etas: &[Vec3]) -> Option<f64> {
        let mut min_sq: Option<f64> = None;
        for (i, a) in etas.iter().enumerate() {
            for b in &etas[i + 1..] {
                let d_sq = (a.xy() - b.xy()).norm_squared();
                min_sq = Some(min_sq.map_or(d_sq, |m| m.min(d_sq)));
            }
        }
        min_sq.map(f64::sqrt)
    }

    fn separation_pushed(etas: &[Vec3]) -> Option<f64> {
        let mut acc = MetricsAccumulator::new(
            vec![String::new(); etas.len()],
            vec![Vec3::zeros(); etas.len()],
            Vec3::repeat(1.0),
            Vec3::repeat(1.0),
        );
        acc.push_swarm(0.0, etas, |e| e);
        acc.min_sep
    }

    #[test]
    fn separation_passes_over_non_finite_poses_and_needs_two_boats() {
        let nan = Vec3::new(f64::NAN, 0.0, 0.0);
        let (a, b) = (Vec3::new(0.0, 0.0, 0.0), Vec3::new(3.0, 4.0, 1.0));
        assert_eq!(separation_pushed(&[a, nan, b]), Some(5.0));
        assert_eq!(separation_pushed(&[nan, a]), None);
        assert_eq!(separation_pushed(&[a]), None);
        assert_eq!(separation_pushed(&[]), None);
        // Two boats on the same spot: 0, not "no pair".
        assert_eq!(separation_pushed(&[b, b]), Some(0.0));
    }

    fn accumulator(n: usize) -> MetricsAccumulator {
        MetricsAccumulator::new(
            vec![String::new(); n],
            vec![Vec3::zeros(); n],
            Vec3::repeat(1.0),
            Vec3::repeat(1.0),
        )
    }

    #[test]
    fn rows_of_separations_pass_over_non_finite_poses_and_need_two_boats() {
        let nan = Vec3::new(f64::NAN, 0.0, 0.0);
        let (a, b) = (Vec3::new(0.0, 0.0, 0.0), Vec3::new(3.0, 4.0, 1.0));
        let mut acc = accumulator(2);
        acc.push_swarm_rows(0.3, 3, &[nan, a, b, nan, nan, nan], |e| e);
        assert_eq!((acc.min_sep, acc.samples, acc.last_t), (None, 3, 0.3));
        acc.push_swarm_rows(0.5, 2, &[a, b, b, b], |e| e);
        assert_eq!((acc.min_sep, acc.samples, acc.last_t), (Some(0.0), 5, 0.5));
        acc.push_swarm_rows(0.9, 0, &[], |e| e);
        assert_eq!((acc.samples, acc.last_t), (5, 0.5));
        let mut one = accumulator(1);
        one.push_swarm_rows(0.1, 2, &[a, b], |e| e);
        assert_eq!((one.min_sep, one.samples), (None, 2));
    }

    proptest::proptest! {
        /// Rows of instants pushed at once give the figures of the instants pushed one by
        /// one, bit for bit, NaN poses included.
        #[test]
        fn rows_of_separations_equal_instants_one_by_one(
            n in 1usize..8,
            xy in proptest::collection::vec((-1e4f64..1e4, -1e4f64..1e4, 0u8..40), 0..80),
            cut in 0usize..12,
        ) {
            let mut etas: Vec<Vec3> = xy
                .iter()
                .map(|&(x, y, nan)| Vec3::new(if nan == 0 { f64::NAN } else { x }, y, 0.3))
                .collect();
            etas.truncate(etas.len() / n * n);
            let rows = etas.len() / n;
            let cut = cut.min(rows);
            let (mut one, mut at_once) = (accumulator(n), accumulator(n));
            for (k, row) in etas.chunks(n).enumerate() {
                one.push_swarm(k as f64, row, |e| e);
            }
            at_once.push_swarm_rows(cut as f64 - 1.0, cut, &etas[..cut * n], |e| e);
            at_once.push_swarm_rows(rows as f64 - 1.0, rows - cut, &etas[cut * n..], |e| e);
            proptest::prop_assert_eq!(at_once.min_sep.map(f64::to_bits), one.min_sep.map(f64::to_bits));
            proptest::prop_assert_eq!(at_once.samples, one.samples);
            if rows > 0 {
                proptest::prop_assert_eq!(at_once.last_t, one.last_t);
            }
        }

        /// The separation equals nalgebra's formula bit for bit, for any finite poses.
        #[test]
        fn separation_equals_nalgebras_formula_bit_for_bit(
            xy in proptest::collection::vec((-1e4f64..1e4, -1e4f64..1e4), 0..12),
        ) {
            let etas: Vec<Vec3> = xy.iter().map(|&(x, y)| Vec3::new(x, y, 0.3)).collect();
            let got = separation_pushed(&etas).map(f64::to_bits);
            let want = separation_by_nalgebra(&etas).map(f64::to_bits);
            proptest::prop_assert_eq!(got, want);
        }

        /// A boat's figures over a run of instants equal those of the run cut anywhere into
        /// blocks and merged in order (the pipeline's blocks): exactly for maxima, counts and
        /// the settling time, to rounding for the sums.
        #[test]
        fn block_figures_merged_in_order_equal_the_whole_run(
            errs in proptest::collection::vec(0.0f64..0.1, 1..200),
            cuts in proptest::collection::vec(0usize..200, 0..6),
            z in proptest::collection::vec(-0.6f64..0.6, 200),
        ) {
            let k_b = Vec3::new(0.6, 0.6, 0.2);
            let offset = Vec3::new(1.0, -1.0, 0.0);
            let eta_d = Vec3::zeros();
            let at = |k: usize| {
                let mut s = sample(offset + Vec3::new(errs[k], 0.0, 0.0), errs[k]);
                s.z1 = Vec3::new(z[k], 0.0, 0.0);
                s.tau = Vec3::new(z[k], 1.0, 0.0);
                (k as f64 * 0.5, s)
            };
            let n = errs.len();
            let mut whole = BoatAcc::new();
            for k in 0..n {
                let (t, s) = at(k);
                whole.push(t, &eta_d, &offset, &k_b, &s);
            }
            let mut cuts: Vec<usize> = cuts.into_iter().map(|c| c % (n + 1)).collect();
            cuts.push(0);
            cuts.push(n);
            cuts.sort_unstable();
            let mut merged = BoatAcc::new();
            for w in cuts.windows(2) {
                let mut block = BoatAcc::new();
                for k in w[0]..w[1] {
                    let (t, s) = at(k);
                    block.push(t, &eta_d, &offset, &k_b, &s);
                }
                merged.merge(&block);
            }
            proptest::prop_assert_eq!(merged.samples, whole.samples);
            proptest::prop_assert_eq!(merged.blf_first, whole.blf_first);
            proptest::prop_assert_eq!(merged.blf_max, whole.blf_max);
            proptest::prop_assert_eq!(merged.tau_abs_max, whole.tau_abs_max);
            proptest::prop_assert_eq!(merged.err_max, whole.err_max);
            proptest::prop_assert_eq!(merged.err_count, whole.err_count);
            proptest::prop_assert_eq!(merged.settled_since, whole.settled_since);
            proptest::prop_assert_eq!(merged.settled_throughout, whole.settled_throughout);
            proptest::prop_assert_eq!(merged.vel.count, whole.vel.count);
            proptest::prop_assert!((merged.err_sum - whole.err_sum).abs() <= 1e-12 * whole.err_sum.abs().max(1.0));
            proptest::prop_assert!((merged.vel.sum_sq - whole.vel.sum_sq).norm() <= 1e-12 * whole.vel.sum_sq.norm().max(1.0));
        }
    }
}
