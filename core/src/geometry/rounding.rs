//! `floor` and `round` of finite values without the library call.
//!
//! The baseline x86-64 target has no rounding instruction (SSE4.1 is not
//! assumed), so `f64::floor` and `f64::round` are calls into the C
//! library; in the grids' and the projection's inner loops those calls
//! were several per cent of a registration. These give the library's
//! answers below 2⁶³ in magnitude (the tests compare them); beyond it the
//! cast saturates at ±2⁶³, a value outside every grid and image either way.
//! A negative zero may come back as zero: equal in every comparison.

/// `x.floor()`: the cast truncates toward zero, one step down corrects a
/// negative fraction (the difference of a value and its truncation is
/// exact).
#[inline]
pub fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x { t - 1.0 } else { t }
}

/// `x.round()`, halves away from zero.
#[inline]
pub fn round(x: f64) -> f64 {
    let t = x as i64 as f64;
    let f = x - t;
    if f >= 0.5 {
        t + 1.0
    } else if f <= -0.5 {
        t - 1.0
    } else {
        t
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::SplitMix64;

    #[test]
    fn they_answer_as_the_library_does() {
        let mut r = SplitMix64::new(12);
        let mut xs: Vec<f64> = (0..20_000).map(|k| (r.next_f64() - 0.5) * 10f64.powi(k % 12)).collect();
        // Halves, whole values, and the values next to them.
        for h in [0.5, 1.5, 2.5, 1.0, 2.0, 0.0, 4503599627370495.5, 2f64.powi(52), 2f64.powi(62)] {
            for x in [h, -h, f64::next_up(h), f64::next_down(h), -f64::next_up(h), -f64::next_down(h)] {
                xs.push(x);
            }
        }
        xs.push(0.49999999999999994);
        xs.push(-0.49999999999999994);
        for x in xs {
            // Equal as values: −0.0 may come back as 0.0, which the
            // callers' comparisons and casts do not tell apart.
            assert_eq!(floor(x), x.floor(), "floor {x}");
            assert_eq!(round(x), x.round(), "round {x}");
        }
        // Beyond the cast's range: still far outside any grid or image.
        assert!(floor(1e300) >= 9e18 && floor(-1e300) <= -9e18);
        assert!(round(1e300) >= 9e18 && round(-1e300) <= -9e18);
    }
}
