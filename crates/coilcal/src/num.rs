//! Numbers as coilcal writes them, in files and in messages: [`fmt_num`] reads back bit for bit.

/// Formats a number so that it reads back bit for bit: `n/a` for NaN; Rust's shortest round-trip
/// `{}` for 0 and 1e-3 ≤ |x| < 1e6; otherwise the shortest round-trip scientific `{:e}` (e.g. `1e-9`).
/// Infinities are written `inf`/`-inf`, which the readers reject.
pub fn fmt_num(x: f64) -> String {
    if x.is_nan() {
        "n/a".to_string()
    } else if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
        format!("{x}")
    } else {
        format!("{x:e}")
    }
}

/// [`fmt_num`] for a finite number, `n/a` for any other (an infinite sd, a statistic that could not
/// be computed): the cells of the tables whose readers take `n/a` as "not known".
pub fn fmt_finite(x: f64) -> String {
    if x.is_finite() {
        fmt_num(x)
    } else {
        "n/a".to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn fmt_finite_writes_na_for_anything_not_finite() {
        assert_eq!(fmt_finite(f64::INFINITY), "n/a");
        assert_eq!(fmt_finite(f64::NEG_INFINITY), "n/a");
        assert_eq!(fmt_finite(f64::NAN), "n/a");
        assert_eq!(fmt_finite(1e-9), fmt_num(1e-9));
    }

    #[test]
    fn fmt_num_examples() {
        assert_eq!(fmt_num(f64::NAN), "n/a");
        assert_eq!(fmt_num(0.0), "0");
        assert_eq!(fmt_num(-0.0), "-0");
        assert_eq!(fmt_num(1e-9), "1e-9");
        assert_eq!(fmt_num(0.001), "0.001");
        assert_eq!(fmt_num(0.02), "0.02");
        assert_eq!(fmt_num(-1.5), "-1.5");
        assert_eq!(fmt_num(999999.5), "999999.5");
        assert_eq!(fmt_num(1e6), "1e6");
        assert_eq!(fmt_num(1.25e-4), "1.25e-4");
        assert_eq!(fmt_num(f64::INFINITY), "inf");
    }

    proptest! {
        #[test]
        fn fmt_num_round_trips_bitwise(bits in any::<u64>()) {
            let x = f64::from_bits(bits);
            prop_assume!(x.is_finite());
            let s = fmt_num(x);
            let y: f64 = s.parse().unwrap();
            prop_assert_eq!(x.to_bits(), y.to_bits(), "{} -> {}", x, s);
        }
    }
}
