//! Run-time choice of the instruction set of the hot kernels.
//!
//! The core compiles for baseline x86-64 (SSE2). The hot paths (the belief step with its stencil
//! matvec and PCG passes, and PathMI's scoring with its spans) are compiled a second and a third
//! time with AVX2 and with AVX-512 (`#[target_feature]` copies of the same `#[inline(always)]`
//! code, see [`multiversion!`]), and the widest set the CPU has is used. The level can be forced
//! down with the environment variable `HBRL_SIMD` (`sse2`, `avx2`, `avx512`; read on first use)
//! or [`set_level`].
//!
//! **Results do not depend on the level.** The copies are the same source: the reductions keep
//! their fixed lane order ([`crate::parallel`]), Rust never contracts `a * b + c` into a fused
//! multiply-add (no `mul_add` is used), and `exp` is the same libm call on every path (a vector
//! `exp` would round differently). Every level gives the same bits; a test forces each one.

use std::sync::atomic::{AtomicU8, Ordering};

use crate::error::{Error, Result};

/// Name of the environment variable that caps the level on first use.
pub const ENV_VAR: &str = "HBRL_SIMD";

/// An instruction-set level of the hot kernels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Level {
    /// No vector extension (architectures other than x86-64).
    Scalar,
    /// Baseline x86-64: 2-wide SSE2.
    Sse2,
    /// 4-wide AVX2.
    Avx2,
    /// 8-wide AVX-512 (AVX-512F).
    Avx512,
}

impl Level {
    /// The level's name: `"scalar"`, `"sse2"`, `"avx2"` or `"avx512"`.
    pub fn name(self) -> &'static str {
        match self {
            Level::Scalar => "scalar",
            Level::Sse2 => "sse2",
            Level::Avx2 => "avx2",
            Level::Avx512 => "avx512",
        }
    }

    /// The level named `name` (as [`Level::name`]).
    pub fn from_name(name: &str) -> Result<Self> {
        match name.trim().to_ascii_lowercase().as_str() {
            "scalar" => Ok(Level::Scalar),
            "sse2" => Ok(Level::Sse2),
            "avx2" => Ok(Level::Avx2),
            "avx512" => Ok(Level::Avx512),
            other => Err(Error::invalid(
                "simd",
                format!("must be one of 'scalar', 'sse2', 'avx2', 'avx512' (got '{other}')"),
            )),
        }
    }

    fn code(self) -> u8 {
        self as u8 + 1
    }

    fn from_code(c: u8) -> Option<Self> {
        match c {
            1 => Some(Level::Scalar),
            2 => Some(Level::Sse2),
            3 => Some(Level::Avx2),
            4 => Some(Level::Avx512),
            _ => None,
        }
    }
}

/// The widest level this CPU supports.
pub fn detected() -> Level {
    #[cfg(target_arch = "x86_64")]
    {
        if std::arch::is_x86_feature_detected!("avx512f") {
            return Level::Avx512;
        }
        if std::arch::is_x86_feature_detected!("avx2") {
            return Level::Avx2;
        }
        Level::Sse2
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        Level::Scalar
    }
}

/// Every level this CPU supports, narrowest first.
pub fn available() -> Vec<Level> {
    let top = detected();
    [Level::Scalar, Level::Sse2, Level::Avx2, Level::Avx512]
        .into_iter()
        .filter(|&l| l <= top && (l != Level::Scalar || top == Level::Scalar))
        .collect()
}

/// 0: not chosen yet.
static LEVEL: AtomicU8 = AtomicU8::new(0);

/// The level in use (chosen on first call: the detected one, capped by `HBRL_SIMD`; an invalid
/// or unsupported value of the variable is ignored).
pub fn level() -> Level {
    if let Some(l) = Level::from_code(LEVEL.load(Ordering::Relaxed)) {
        return l;
    }
    let top = detected();
    let l = std::env::var(ENV_VAR)
        .ok()
        .and_then(|s| Level::from_name(&s).ok())
        .filter(|l| available().contains(l))
        .unwrap_or(top);
    LEVEL.store(l.code(), Ordering::Relaxed);
    l
}

/// Uses `level` from now on; an error if this CPU does not support it.
pub fn set_level(level: Level) -> Result<()> {
    if !available().contains(&level) {
        let names: Vec<&str> = available().iter().map(|l| l.name()).collect();
        return Err(Error::invalid(
            "simd",
            format!(
                "'{}' is not supported by this CPU (available: {})",
                level.name(),
                names.join(", ")
            ),
        ));
    }
    LEVEL.store(level.code(), Ordering::Relaxed);
    Ok(())
}

/// Defines `fn $name(args) -> ret { body }` compiled three times (baseline, AVX2, AVX-512) and
/// dispatched on [`level`]. The body should only call `#[inline(always)]` code, so that all of
/// it is compiled for the chosen instruction set.
macro_rules! multiversion {
    ($(#[$meta:meta])* $vis:vis fn $name:ident$(<$lt:lifetime>)?($($arg:ident : $ty:ty),* $(,)?) -> $ret:ty $body:block) => {
        $(#[$meta])*
        $vis fn $name$(<$lt>)?($($arg: $ty),*) -> $ret {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2")]
                unsafe fn avx2$(<$lt>)?($($arg: $ty),*) -> $ret $body
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512$(<$lt>)?($($arg: $ty),*) -> $ret $body
                match $crate::simd::level() {
                    // SAFETY: `level()` only reports instruction sets the CPU has (`available`).
                    $crate::simd::Level::Avx512 => return unsafe { avx512($($arg),*) },
                    // SAFETY: as above.
                    $crate::simd::Level::Avx2 => return unsafe { avx2($($arg),*) },
                    _ => {}
                }
            }
            $body
        }
    };
}
pub(crate) use multiversion;
