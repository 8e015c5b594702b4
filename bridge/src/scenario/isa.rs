//! The instruction set that the in-process stepping ([`super::pipeline`]) runs on.
//!
//! The released binary is built for plain x86-64 (SSE2), so that it runs on any x86-64 board.
//! The stepping loop is compiled a second time with AVX2 and FMA, the vector extensions of
//! x86-64-v3 (most x86-64 processors since 2013, though not every small Atom, Celeron or
//! Pentium), and that copy is taken where the processor has them, found out at run time. The controller, the plant and the figures are forced inline into both copies
//! (`Controller::step_into`, `Vessel::step_inline`), so each copy holds the whole step.
//! Rust does not fuse a multiply and an add unless asked to (`mul_add`, which is exact either
//! way), so both copies compute the same bits: only the instructions differ (VEX three-operand
//! forms, wider registers). `bridge/tests/scenario_threads.rs` checks that.

use std::fmt;

/// An instruction set the stepping loop is compiled for.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Isa {
    /// Plain x86-64 (or whatever the binary was built for): runs everywhere.
    Portable,
    /// x86-64 with AVX2 and FMA.
    X86_64V3,
}

impl Isa {
    /// Every variant, narrowest first.
    pub const ALL: [Isa; 2] = [Isa::Portable, Isa::X86_64V3];

    /// The name users give (`--isa`) and `metrics.json` reports.
    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::X86_64V3 => "x86-64-v3",
        }
    }

    /// Whether this processor runs it.
    pub fn available(self) -> bool {
        match self {
            Isa::Portable => true,
            Isa::X86_64V3 => x86_64_v3(),
        }
    }

    /// The widest one this processor runs.
    pub fn best() -> Isa {
        if Isa::X86_64V3.available() {
            Isa::X86_64V3
        } else {
            Isa::Portable
        }
    }

    /// The variant of `name` ([`Isa::name`]).
    pub fn from_name(name: &str) -> Option<Isa> {
        Isa::ALL.into_iter().find(|i| i.name() == name)
    }
}

impl fmt::Display for Isa {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

#[cfg(target_arch = "x86_64")]
fn x86_64_v3() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(not(target_arch = "x86_64"))]
fn x86_64_v3() -> bool {
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_round_trip_and_portable_always_runs() {
        for isa in Isa::ALL {
            assert_eq!(Isa::from_name(isa.name()), Some(isa));
            assert_eq!(isa.to_string(), isa.name());
        }
        assert_eq!(Isa::from_name("avx512"), None);
        assert!(Isa::Portable.available());
        assert!(Isa::best().available());
    }
}
