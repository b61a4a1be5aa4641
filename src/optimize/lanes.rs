//! Four `f64` lanes for the fits' passes over their points: portable
//! ([`Portable`]: `wide::f64x4`, two SSE2 registers on plain x86-64) or,
//! where the CPU has it, one AVX register ([`Avx`], found at run time, so
//! that one binary runs on any x86-64 and is fast on the ones most cells
//! have).
//!
//! Both do the same IEEE operations in the same order (no fused
//! multiply-add), so their sums are the same to the bit;
//! `geometry::cylinder`'s tests hold them to it. One difference, which no
//! sum shows: `wide` negates as `0 − x`, the AVX type flips the sign bit,
//! so `-(+0)` is `+0` in one and `−0` in the other (and a sum from `+0`
//! of `−0` is `+0`).
//!
//! Pure: no I/O.

use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub};

/// Four `f64` lanes, each operation lane by lane.
pub trait Lane:
    Copy
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Div<Output = Self>
    + Neg<Output = Self>
    + AddAssign
    + MulAssign
{
    /// The lanes, in order.
    fn to_array(self) -> [f64; 4];
    /// Square root.
    fn sqrt(self) -> Self;
    /// `f64::max(self, other)` where `other` is not NaN.
    fn max(self, other: Self) -> Self;
}

/// What makes [`Lane`]s: a token for the instruction set they run on.
pub trait Lanes: Copy {
    /// The four lanes.
    type V: Lane;
    /// `x` in every lane.
    fn splat(self, x: f64) -> Self::V;
    /// Four values, in order.
    fn load(self, x: &[f64; 4]) -> Self::V;
}

/// Lanes on any CPU (`wide::f64x4`).
#[derive(Debug, Clone, Copy, Default)]
pub struct Portable;

impl Lane for wide::f64x4 {
    #[inline(always)]
    fn to_array(self) -> [f64; 4] {
        wide::f64x4::to_array(self)
    }
    #[inline(always)]
    fn sqrt(self) -> Self {
        wide::f64x4::sqrt(self)
    }
    #[inline(always)]
    fn max(self, other: Self) -> Self {
        wide::f64x4::max(self, other)
    }
}

impl Lanes for Portable {
    type V = wide::f64x4;
    #[inline(always)]
    fn splat(self, x: f64) -> wide::f64x4 {
        wide::f64x4::splat(x)
    }
    #[inline(always)]
    fn load(self, x: &[f64; 4]) -> wide::f64x4 {
        wide::f64x4::from(*x)
    }
}

#[cfg(target_arch = "x86_64")]
pub use avx::{Avx, AvxF64x4};

#[cfg(target_arch = "x86_64")]
mod avx {
    // Every `unsafe` below is an AVX intrinsic (or an unaligned load or
    // store of four `f64` from an array of four). They are sound because an
    // `AvxF64x4` is made only by an `Avx`, and an `Avx` only by
    // `Avx::detect`, after the CPU was found to have AVX.
    #![allow(unsafe_code)]

    use super::{Lane, Lanes};
    use std::arch::x86_64::{
        __m256d, _mm256_add_pd, _mm256_div_pd, _mm256_loadu_pd, _mm256_max_pd, _mm256_mul_pd, _mm256_set1_pd,
        _mm256_sqrt_pd, _mm256_storeu_pd, _mm256_sub_pd, _mm256_xor_pd,
    };
    use std::ops::{Add, AddAssign, Div, Mul, MulAssign, Neg, Sub};

    /// Proof that the CPU has AVX: the only maker of [`AvxF64x4`].
    #[derive(Debug, Clone, Copy)]
    pub struct Avx(());

    impl Avx {
        /// `Some` where the CPU has AVX.
        #[must_use]
        pub fn detect() -> Option<Self> {
            std::arch::is_x86_feature_detected!("avx").then_some(Self(()))
        }
    }

    /// Four `f64` in one AVX register.
    #[derive(Debug, Clone, Copy)]
    pub struct AvxF64x4(__m256d);

    impl Lanes for Avx {
        type V = AvxF64x4;
        #[inline(always)]
        fn splat(self, x: f64) -> AvxF64x4 {
            // SAFETY: `self` proves AVX (module note).
            AvxF64x4(unsafe { _mm256_set1_pd(x) })
        }
        #[inline(always)]
        fn load(self, x: &[f64; 4]) -> AvxF64x4 {
            // SAFETY: `self` proves AVX; `x` is four readable `f64`.
            AvxF64x4(unsafe { _mm256_loadu_pd(x.as_ptr()) })
        }
    }

    macro_rules! binary {
        ($op:ident, $f:ident, $intrinsic:ident, $assign:ident, $fa:ident) => {
            impl $op for AvxF64x4 {
                type Output = Self;
                #[inline(always)]
                fn $f(self, o: Self) -> Self {
                    // SAFETY: a value proves AVX (module note).
                    Self(unsafe { $intrinsic(self.0, o.0) })
                }
            }
            impl $assign for AvxF64x4 {
                #[inline(always)]
                fn $fa(&mut self, o: Self) {
                    *self = $op::$f(*self, o);
                }
            }
        };
    }
    binary!(Add, add, _mm256_add_pd, AddAssign, add_assign);
    binary!(Mul, mul, _mm256_mul_pd, MulAssign, mul_assign);

    impl Sub for AvxF64x4 {
        type Output = Self;
        #[inline(always)]
        fn sub(self, o: Self) -> Self {
            // SAFETY: a value proves AVX (module note).
            Self(unsafe { _mm256_sub_pd(self.0, o.0) })
        }
    }

    impl Div for AvxF64x4 {
        type Output = Self;
        #[inline(always)]
        fn div(self, o: Self) -> Self {
            // SAFETY: a value proves AVX (module note).
            Self(unsafe { _mm256_div_pd(self.0, o.0) })
        }
    }

    impl Neg for AvxF64x4 {
        type Output = Self;
        /// The sign bit flipped, as `-x` of an `f64` (`wide` 0.7 computes
        /// `0 − x`, which differs only for `+0`: module note).
        #[inline(always)]
        fn neg(self) -> Self {
            // SAFETY: a value proves AVX (module note).
            Self(unsafe { _mm256_xor_pd(self.0, _mm256_set1_pd(-0.0)) })
        }
    }

    impl Lane for AvxF64x4 {
        #[inline(always)]
        fn to_array(self) -> [f64; 4] {
            let mut out = [0.0; 4];
            // SAFETY: a value proves AVX; `out` is four writable `f64`.
            unsafe { _mm256_storeu_pd(out.as_mut_ptr(), self.0) };
            out
        }
        #[inline(always)]
        fn sqrt(self) -> Self {
            // SAFETY: a value proves AVX (module note).
            Self(unsafe { _mm256_sqrt_pd(self.0) })
        }
        /// `maxpd` returns its second operand where either is NaN: the
        /// `f64::max` of a NaN `self` and a number `other`.
        #[inline(always)]
        fn max(self, other: Self) -> Self {
            // SAFETY: a value proves AVX (module note).
            Self(unsafe { _mm256_max_pd(self.0, other.0) })
        }
    }
}
