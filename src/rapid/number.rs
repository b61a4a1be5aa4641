//! Precision-aware `num` text.
//!
//! Pure. RAPID `num` is IEEE single precision and the controller saves it
//! with about 6 significant digits (`-1.85403E-06`, `[80.8801,-0.792657,372.832]`,
//! rapid-tooldata.md §8). We therefore write every number as the controller
//! would save it — 6 significant digits of its `f32` value, `%g` style — so
//! that loading and re-saving a module we wrote changes nothing. Quaternions
//! get the digit-level search of [`format_orient`] so that they stay
//! normalised to `|‖q‖ − 1| < 1e-6` *after* rounding (§3).

/// Format like C's `%.6g` (upper-case `E`, at least two exponent digits):
/// the text the controller would save for this `num`. `-0` prints as `0`.
///
/// # Panics
/// Never for finite input; non-finite input is a programmer error (callers
/// validate first) and is caught by a debug assertion.
#[must_use]
pub fn format_num(x: f64) -> String {
    debug_assert!(x.is_finite(), "RAPID has no NaN or infinity");
    format_sig(x, 6)
}

/// `%.{sig}g` formatting.
#[must_use]
pub(crate) fn format_sig(x: f64, sig: usize) -> String {
    if x == 0.0 || !x.is_finite() {
        return "0".into();
    }
    // Round first, then decide fixed vs exponent on the rounded value
    // (that is what %g does: 999999.5 becomes 1E+06).
    let sci = format!("{:.*e}", sig - 1, x);
    let (mantissa, exp) = sci.split_once('e').expect("scientific format has an exponent");
    let exp: i32 = exp.parse().expect("integer exponent");
    if exp < -4 || exp >= sig as i32 {
        let m = trim_zeros(mantissa);
        let sign = if exp < 0 { '-' } else { '+' };
        format!("{m}E{sign}{:02}", exp.abs())
    } else {
        let decimals = (sig as i32 - 1 - exp).max(0) as usize;
        trim_zeros(&format!("{x:.decimals$}"))
    }
}

fn trim_zeros(s: &str) -> String {
    if s.contains('.') {
        let t = s.trim_end_matches('0').trim_end_matches('.');
        if t == "-0" {
            "0".into()
        } else {
            t.to_string()
        }
    } else {
        s.to_string()
    }
}

/// What the controller keeps of a value we send: parse as `f32`, save with
/// 6 significant digits, read back.
#[must_use]
pub fn controller_resave(x: f64) -> f64 {
    let f = x as f32;
    format_num(f as f64).parse().expect("format_num output parses")
}

/// Text of a unit quaternion with 6 significant digits per component whose
/// rounded values still satisfy `|‖q‖ − 1| < 1e-6` (rapid-tooldata.md §3,
/// the writer procedure): the input rounded as given when that is within
/// the tolerance — so printing what was printed gives the same text
/// (found by fuzzing: re-normalising first let the last digits walk by one
/// unit at every round trip) — else the normalised input, each component
/// tried at its rounded value and one unit of the last digit either side,
/// the combination with the smallest norm error winning (81 candidates).
///
/// The sign is made canonical (`q1 ≥ 0`).
#[must_use]
pub fn format_orient(q: [f64; 4]) -> ([String; 4], f64) {
    let norm_error = |v: &[f64; 4]| (v.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs();
    let q = if q[0] < 0.0 { q.map(|c| -c) } else { q };
    let plain = q.map(|c| format_num(c).parse::<f64>().unwrap_or(c));
    if norm_error(&plain) < 1e-6 {
        return (plain.map(format_num), norm_error(&plain));
    }
    // Scaled by the largest component first, so that neither huge nor tiny
    // components overflow or underflow the norm.
    let m = q.iter().fold(0.0f64, |m, c| m.max(c.abs()));
    if m == 0.0 || !m.is_finite() {
        // No direction to normalise to (found by fuzzing: `[0,0,0,0]` as a
        // load's `aom` made NaN here): written as given, the norm error said.
        return (plain.map(format_num), norm_error(&plain));
    }
    let s = q.map(|c| c / m);
    let n = s.iter().map(|c| c * c).sum::<f64>().sqrt();
    let q = s.map(|c| c / n);
    let candidates: Vec<[f64; 3]> = q
        .iter()
        .map(|&c| {
            let r: f64 = format_num(c).parse().expect("parses");
            let ulp = last_digit_unit(r);
            [r, r - ulp, r + ulp]
        })
        .collect();
    let mut best = ([0.0; 4], f64::INFINITY);
    for a in 0..3 {
        // q1 ≥ 0 is the canonical sign: a nudge must not take it below 0
        // (found by fuzzing: q1 = 0 nudged to −1E-06 printed as a sign flip
        // on the next round trip).
        if candidates[0][a] < 0.0 {
            continue;
        }
        for b in 0..3 {
            for c in 0..3 {
                for d in 0..3 {
                    let v = [candidates[0][a], candidates[1][b], candidates[2][c], candidates[3][d]];
                    let err = (v.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs();
                    // Prefer the plain rounding when it is good enough.
                    let penalty = if (a, b, c, d) == (0, 0, 0, 0) { 0.0 } else { 1e-9 };
                    if err + penalty < best.1 {
                        best = (v, err + penalty);
                    }
                }
            }
        }
    }
    let v = best.0;
    let err = (v.iter().map(|x| x * x).sum::<f64>().sqrt() - 1.0).abs();
    (v.map(format_num), err)
}

/// One unit in the last of 6 significant digits of `x` (0 → 1e-6).
fn last_digit_unit(x: f64) -> f64 {
    if x == 0.0 {
        return 1e-6;
    }
    let exp = x.abs().log10().floor() as i32;
    10f64.powi(exp - 5)
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn a_printed_quaternion_prints_the_same() {
        // The input fuzzing found: normalising before rounding walked the
        // last digits by one unit at every round trip.
        let q = [0.99995, -0.0100008, -0.000614199, -6.14292e-6];
        let (a, _) = format_orient(q);
        assert_eq!(a, ["0.99995", "-0.0100008", "-0.000614199", "-6.14292E-06"]);
        // A quaternion with no direction is written as it is, not as NaN.
        let (z, err) = format_orient([0.0; 4]);
        assert_eq!((z, err), (["0", "0", "0", "0"].map(String::from), 1.0));
        // Huge or tiny components normalise without overflow.
        let (h, _) = format_orient([3e38, 0.0, 0.0, 3e38]);
        assert_eq!(h, ["0.707107", "0", "0", "0.707107"]);
        let (t, _) = format_orient([1e-300, 0.0, 0.0, 0.0]);
        assert_eq!(t, ["1", "0", "0", "0"]);
        // q1 = 0 stays ≥ 0 through the search, and the round trip holds.
        let q = [0.0, -0.242537, 1e-6, -0.970142];
        let (a, _) = format_orient(q);
        assert!(!a[0].starts_with('-'), "{a:?}");
        let v = a.clone().map(|t| t.parse::<f64>().unwrap());
        assert_eq!(format_orient(v).0, a);
    }

    #[test]
    fn like_the_controller_saves() {
        assert_eq!(format_num(-1.85403e-6), "-1.85403E-06");
        assert_eq!(format_num(9e9), "9E+09");
        assert_eq!(format_num(372.832), "372.832");
        assert_eq!(format_num(0.00218631), "0.00218631");
        assert_eq!(format_num(370.5), "370.5");
        assert_eq!(format_num(1.0), "1");
        assert_eq!(format_num(-0.0), "0");
        assert_eq!(format_num(1234.5678), "1234.57");
        assert_eq!(format_num(999999.7), "1E+06");
        assert_eq!(format_num(0.0001), "0.0001");
        assert_eq!(format_num(0.00001234), "1.234E-05");
    }

    proptest! {
        /// Whatever we write, the controller's f32 re-save leaves unchanged
        /// (to the printed digits), so a backup equals what we wrote.
        #[test]
        fn our_output_is_a_fixed_point_of_the_resave(x in -5000.0f64..5000.0) {
            let ours: f64 = format_num(x).parse().unwrap();
            prop_assert_eq!(format_num(controller_resave(ours)), format_num(ours));
        }

        /// Emitted positions below 1 m are within 0.5 µm of the exact value.
        #[test]
        fn position_rounding_below_half_micron(x in -999.9f64..999.9) {
            let ours: f64 = format_num(x).parse().unwrap();
            prop_assert!((ours - x).abs() <= 0.5e-3 + 1e-12);
        }

        #[test]
        fn quaternions_stay_normalised(a in -1.0f64..1.0, b in -1.0f64..1.0, c in -1.0f64..1.0, d in -1.0f64..1.0) {
            prop_assume!((a * a + b * b + c * c + d * d).sqrt() > 1e-3);
            let (text, err) = format_orient([a, b, c, d]);
            let v: Vec<f64> = text.iter().map(|t| t.parse().unwrap()).collect();
            let n = v.iter().map(|x| x * x).sum::<f64>().sqrt();
            prop_assert!((n - 1.0).abs() < 1e-6, "{text:?} {n}");
            prop_assert!((n - 1.0).abs() - err < 1e-15);
            prop_assert!(v[0] >= 0.0);
            // Printing what was printed changes nothing (a backup read
            // back and written again is the same text).
            let (again, _) = format_orient([v[0], v[1], v[2], v[3]]);
            prop_assert_eq!(again, text);
        }
    }
}
