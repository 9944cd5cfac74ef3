//! The instruction sets the kernels may use on this CPU: CPUID, capped by `MIDMOE_ISA`.
//!
//! One source for every kernel family (f32 GEMM and convolutions, int8, linear, norm,
//! attention): each asks [`caps`] instead of testing CPUID itself, so a cap applies to all
//! of them at once. The cap names a tier:
//!
//! | `MIDMOE_ISA` | what the kernels may use |
//! |---|---|
//! | unset, `native` | everything the CPU has |
//! | `avx512` | AVX-512 F/BW/DQ/VL and AVX2+FMA, no VNNI of either width (a Skylake-class server) |
//! | `avxvnni` | AVX2+FMA and 256-bit AVX-VNNI, no AVX-512 (an Intel NUC 12/13) |
//! | `avx2` | AVX2+FMA only (AMD Zen 2/3, older Intel) |
//! | `portable` | no x86 extension past the baseline (what an ARM build runs) |
//!
//! A cap only removes: `MIDMOE_ISA=avx512` on an AVX2-only CPU is AVX2.

use std::sync::OnceLock;

/// The tiers `MIDMOE_ISA` may name, highest first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum IsaCap {
    /// Baseline only.
    Portable,
    /// AVX2 + FMA.
    Avx2,
    /// AVX2 + FMA + 256-bit AVX-VNNI.
    AvxVnni,
    /// AVX-512 without VNNI.
    Avx512,
    /// No cap.
    Native,
}

/// `MIDMOE_ISA` holds a name that is not a tier.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("MIDMOE_ISA={0:?} is not a tier: expected native, avx512, avxvnni, avx2 or portable")]
pub struct UnknownIsa(pub String);

impl IsaCap {
    /// The tier a `MIDMOE_ISA` value names (empty: no cap).
    pub fn parse(v: &str) -> Result<Self, UnknownIsa> {
        Ok(match v.trim() {
            "" | "native" => Self::Native,
            "avx512" => Self::Avx512,
            "avxvnni" => Self::AvxVnni,
            "avx2" => Self::Avx2,
            "portable" => Self::Portable,
            other => return Err(UnknownIsa(other.to_owned())),
        })
    }

    /// The cap `MIDMOE_ISA` sets (unset: none). Binaries check it at start with this, so a
    /// misspelt tier is an error there rather than a silent portable run.
    pub fn from_env() -> Result<Self, UnknownIsa> {
        Self::parse(&std::env::var("MIDMOE_ISA").unwrap_or_default())
    }
}

/// What the kernels may use here.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Caps {
    /// AVX2 and FMA.
    pub avx2_fma: bool,
    /// AVX-512 F, BW, DQ and VL.
    pub avx512: bool,
    /// AVX-512 VNNI (512-bit `vpdpbusd`), with [`avx512`](Self::avx512).
    pub avx512_vnni: bool,
    /// AVX-VNNI (256-bit VEX `vpdpbusd`), with [`avx2_fma`](Self::avx2_fma).
    pub avx_vnni: bool,
}

impl Caps {
    /// Nothing past the baseline.
    pub const PORTABLE: Caps = Caps {
        avx2_fma: false,
        avx512: false,
        avx512_vnni: false,
        avx_vnni: false,
    };

    /// What this CPU has, before any cap.
    pub fn cpu() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            use std::arch::is_x86_feature_detected as has;
            let avx2_fma = has!("avx2") && has!("fma");
            let avx512 = avx2_fma
                && has!("avx512f")
                && has!("avx512bw")
                && has!("avx512dq")
                && has!("avx512vl");
            Caps {
                avx2_fma,
                avx512,
                avx512_vnni: avx512 && has!("avx512vnni"),
                avx_vnni: avx2_fma && has!("avxvnni"),
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        Self::PORTABLE
    }

    /// These capabilities with `cap` applied.
    pub const fn capped(self, cap: IsaCap) -> Self {
        match cap {
            IsaCap::Native => self,
            IsaCap::Avx512 => Caps {
                avx512_vnni: false,
                avx_vnni: false,
                ..self
            },
            IsaCap::AvxVnni => Caps {
                avx512: false,
                avx512_vnni: false,
                ..self
            },
            IsaCap::Avx2 => Caps {
                avx2_fma: self.avx2_fma,
                ..Self::PORTABLE
            },
            IsaCap::Portable => Self::PORTABLE,
        }
    }

    /// The highest tier these capabilities reach (what reports name).
    pub const fn tier(self) -> &'static str {
        if self.avx512_vnni {
            "avx512-vnni"
        } else if self.avx512 {
            "avx512"
        } else if self.avx_vnni {
            "avxvnni"
        } else if self.avx2_fma {
            "avx2"
        } else {
            "portable"
        }
    }
}

/// What the kernels may use: [`Caps::cpu`] capped by `MIDMOE_ISA` (a name that is not a
/// tier caps to portable; binaries refuse it first, see [`IsaCap::from_env`]). Read once:
/// reading the environment allocates.
pub fn caps() -> Caps {
    static CAPS: OnceLock<Caps> = OnceLock::new();
    *CAPS.get_or_init(|| Caps::cpu().capped(IsaCap::from_env().unwrap_or(IsaCap::Portable)))
}

/// The CPU's model name (`/proc/cpuinfo`), or `unknown CPU`.
pub fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split_once(':'))
                .map(|(_, v)| v.trim().to_owned())
        })
        .unwrap_or_else(|| "unknown CPU".to_owned())
}

/// The SIMD flags the kernels care about that this CPU has (uncapped), space-separated:
/// what every figure names beside itself.
pub fn cpu_flags() -> String {
    let c = Caps::cpu();
    let mut out = Vec::new();
    if c.avx2_fma {
        out.push("avx2 fma");
    }
    if c.avx512 {
        out.push("avx512f/bw/dq/vl");
    }
    if c.avx512_vnni {
        out.push("avx512_vnni");
    }
    if c.avx_vnni {
        out.push("avx_vnni");
    }
    if out.is_empty() {
        out.push("baseline");
    }
    out.join(" ")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_tier_name_parses_and_others_are_refused_by_name() {
        for (name, cap) in [
            ("", IsaCap::Native),
            ("native", IsaCap::Native),
            ("avx512", IsaCap::Avx512),
            ("avxvnni", IsaCap::AvxVnni),
            ("avx2", IsaCap::Avx2),
            ("portable", IsaCap::Portable),
        ] {
            assert_eq!(IsaCap::parse(name), Ok(cap));
        }
        let err = IsaCap::parse("avx-512").unwrap_err();
        assert!(err.to_string().contains("\"avx-512\""), "{err}");
    }

    #[test]
    fn caps_only_remove() {
        let all = Caps {
            avx2_fma: true,
            avx512: true,
            avx512_vnni: true,
            avx_vnni: true,
        };
        assert_eq!(all.capped(IsaCap::Native), all);
        assert_eq!(all.capped(IsaCap::Avx512).tier(), "avx512");
        assert_eq!(all.capped(IsaCap::AvxVnni).tier(), "avxvnni");
        assert_eq!(all.capped(IsaCap::Avx2).tier(), "avx2");
        assert_eq!(all.capped(IsaCap::Portable), Caps::PORTABLE);
        let avx2_only = all.capped(IsaCap::Avx2);
        // A cap above what the CPU has adds nothing.
        assert_eq!(avx2_only.capped(IsaCap::Avx512), avx2_only);
        assert_eq!(Caps::PORTABLE.capped(IsaCap::Avx2), Caps::PORTABLE);
    }
}
