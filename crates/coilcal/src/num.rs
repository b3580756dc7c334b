//! Numbers as coilcal writes them, in files and in messages: [`fmt_num`] reads back bit for bit.

/// Formats a number so that it reads back bit for bit: `n/a` for NaN; Rust's shortest round-trip
/// `{}` for 0 and 1e-3 ≤ |x| < 1e6; otherwise the shortest round-trip scientific `{:e}` (e.g. `1e-9`).
/// Infinities are written `inf`/`-inf`, which the readers reject.
pub fn fmt_num(x: f64) -> String {
    let mut s = String::new();
    push_num(&mut s, x);
    s
}

/// [`fmt_num`] appended to `out` (no allocation of its own: the tables' cells go straight into
/// their line).
///
/// The shortest round-trip digits (the closest to x of the shortest decimals that read back as x)
/// are `zmij`'s, several times faster than core's; they are the digits `{}` and `{:e}` print, laid
/// out as those print them, which the tests check against core's own formatting.
pub fn push_num(out: &mut String, x: f64) {
    use std::fmt::Write;
    if x.is_nan() {
        out.push_str("n/a");
    } else if x == 0.0 || !x.is_finite() || short_expansion(x) {
        // "0", "-0", "inf", "-inf", and the numbers whose shortest decimals may tie, in core's
        // words. Writing into a String cannot fail.
        let _ = if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
            write!(out, "{x}")
        } else {
            write!(out, "{x:e}")
        };
    } else {
        let mut buf = zmij::Buffer::new();
        let (negative, digits, n, exp) = decimal(buf.format_finite(x));
        if negative {
            out.push('-');
        }
        lay_out(out, &digits[..n], exp, (1e-3..1e6).contains(&x.abs()));
    }
}

/// Whether the exact decimal expansion of the finite non-zero `x` has at most 18 significant digits
/// (or `x` ≥ 2⁶⁴, not looked into). Only such a number can lie exactly halfway between two shortest
/// decimals (2⁻²⁵ = 2.98023223876953125e-8, between …312e-8 and …313e-8), and zmij and core break
/// that tie differently (to the even digit, and up); any other has one closest shortest decimal.
/// x = m·2ᵉ (m odd): for e < 0 its expansion is the digits of m·5⁻ᵉ, at least 20 of them when
/// −e > 27 (5²⁸ > 10¹⁹); for e ≥ 0, those of the integer m·2ᵉ without its trailing zeros.
fn short_expansion(x: f64) -> bool {
    let bits = x.abs().to_bits();
    let (biased, fraction) = ((bits >> 52) as i32, bits & ((1 << 52) - 1));
    let (mut m, mut e) = if biased == 0 {
        (fraction, -1074)
    } else {
        (fraction | (1 << 52), biased - 1075)
    };
    let tz = m.trailing_zeros();
    m >>= tz;
    e += tz as i32;
    let mut v = if e >= 0 {
        if e + (64 - m.leading_zeros() as i32) > 64 {
            return true;
        }
        (m as u128) << e
    } else if -e > 27 {
        return false;
    } else {
        m as u128 * 5u128.pow((-e) as u32)
    };
    while v % 10 == 0 {
        v /= 10;
    }
    v < 1_000_000_000_000_000_000
}

/// The digits d₁d₂…dₙ (no leading or trailing zero; at most 17) and exponent e of a finite non-zero
/// number written as zmij writes it (`1.5e-7`, `123.0`, `0.00123`, `-4e+20`): x = ±0.d₁d₂…dₙ × 10ᵉ.
/// Returns the sign, the digits' buffer, their count and e.
fn decimal(s: &str) -> (bool, [u8; 32], usize, i32) {
    let (negative, s) = match s.strip_prefix('-') {
        Some(rest) => (true, rest),
        None => (false, s),
    };
    let (mantissa, e10) = match s.split_once(['e', 'E']) {
        Some((m, e)) => (m, e.trim_start_matches('+').parse::<i32>().unwrap_or(0)),
        None => (s, 0),
    };
    let mut point = mantissa.find('.').unwrap_or(mantissa.len()) as i32;
    let mut digits = [0u8; 32];
    let mut n = 0;
    for d in mantissa.bytes().filter(u8::is_ascii_digit) {
        if n == 0 && d == b'0' {
            point -= 1;
        } else if n < digits.len() {
            digits[n] = d;
            n += 1;
        }
    }
    while n > 0 && digits[n - 1] == b'0' {
        n -= 1;
    }
    (negative, digits, n, point + e10)
}

/// 0.d₁…dₙ × 10ᵉ as core's shortest `{}` (`plain`: `0.00123`, `12.5`, `1200`) or `{:e}`
/// (`1.25e-7`, `1e20`) writes it.
fn lay_out(out: &mut String, digits: &[u8], exp: i32, plain: bool) {
    use std::fmt::Write;
    // The digits are ASCII.
    let push = |out: &mut String, d: &[u8]| out.push_str(std::str::from_utf8(d).unwrap_or(""));
    let n = digits.len() as i32;
    if !plain {
        push(out, &digits[..1]);
        if n > 1 {
            out.push('.');
            push(out, &digits[1..]);
        }
        let _ = write!(out, "e{}", exp - 1);
    } else if exp <= 0 {
        out.push_str("0.");
        out.extend(std::iter::repeat_n('0', (-exp) as usize));
        push(out, digits);
    } else if exp < n {
        push(out, &digits[..exp as usize]);
        out.push('.');
        push(out, &digits[exp as usize..]);
    } else {
        push(out, digits);
        out.extend(std::iter::repeat_n('0', (exp - n) as usize));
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

    /// fmt_num as core's formatting writes it (the reference of `push_num`'s layout).
    fn core_fmt(x: f64) -> String {
        if x.is_nan() {
            "n/a".to_string()
        } else if x == 0.0 || (1e-3..1e6).contains(&x.abs()) {
            format!("{x}")
        } else {
            format!("{x:e}")
        }
    }

    #[test]
    fn fmt_num_writes_what_core_writes() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(25);
        let mut special = vec![
            f64::MIN_POSITIVE,
            f64::MAX,
            f64::MIN,
            f64::EPSILON,
            5e-324,
            1e-3,
            1e6,
            999_999.999_999_999_9,
            0.000_999_999_999_999_999_9,
            1e23,
            9007199254740993.0,
            0.1 + 0.2,
        ];
        special.extend((-320..308).map(|k| 10f64.powi(k)));
        special.extend((-1074..1024).map(|k| 2f64.powi(k)));
        let random_bits = (0..400_000).map(|_| f64::from_bits(rng.random::<u64>()));
        // Numbers as the tables hold them: a few significant digits to full precision, 1e-15 to 1e12.
        let mut rng2 = rand_chacha::ChaCha8Rng::seed_from_u64(26);
        let typical = (0..400_000).map(move |i| {
            let x = 10f64.powf(rng2.random_range(-15.0..12.0)) * rng2.random_range(-1.0..1.0);
            let digits = i % 18;
            if digits == 0 {
                x
            } else {
                format!("{x:.digits$e}").parse().unwrap_or(x)
            }
        });
        for x in special
            .into_iter()
            .flat_map(|x| [x, -x, x.next_up(), x.next_down()])
            .chain(random_bits)
            .chain(typical)
        {
            if x.is_finite() {
                assert_eq!(fmt_num(x), core_fmt(x), "{x:e} (bits {:#x})", x.to_bits());
            }
        }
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
