//! Regular vector spherical harmonics (VSH): the basis fields of the coil models.
//!
//! ## Definition
//!
//! In a source-free region a magnetic field is the gradient of a harmonic scalar potential, and the
//! regular (interior) expansion about an origin is
//!
//! B(r) = Σ_{l≥1} Σ_{m=−l..l} β_lm w_lm(r),   w_lm(r) = −√(μ0/l) ∇(r^l Y_lm(θ, φ)),
//!
//! the bfieldtools "energy" normalisation with R = 1 m: each unit coefficient carries field energy 1/2 J
//! inside the unit ball, and over any ball about the origin the w_lm are mutually orthogonal, with
//! ∫_{|r|<R} |w_lm|² dV = μ0 R^{2l+1}. Y_lm are the real orthonormal spherical harmonics
//!
//! Y_lm = N_lm P̃_l^{|m|}(cos θ) · { cos |m|φ (m < 0);  1 (m = 0);  (−1)^m sin mφ (m > 0) },
//! N_lm = √((2l+1)/(4π) · (l−|m|)!/(l+|m|)!) · (√2 if m ≠ 0),
//!
//! with P̃ the associated Legendre function without the Condon–Shortley phase. This is the convention of
//! `bfieldtools.sphtools.basis_fields(p, lmax, normalization="energy", R=1)[1]`, checked against
//! `tests/data/vsh_bfieldtools_energy.tsv` to 1e-10.
//!
//! ## Computation without singularities
//!
//! r^l P̃_l^m(cos θ) (cos mφ, sin mφ) = q_l^m(z, r²) · (C_m, S_m)(x, y), where C_m + iS_m = (x + iy)^m
//! (sectoral step C_{m+1} = xC_m − yS_m, S_{m+1} = xS_m + yC_m) and q_l^m = r^{l−m} P_l^{(m)}(z/r) is a
//! polynomial obeying the vertical three-term recurrence
//!
//! q_m^m = (2m−1)!!,  q_{m+1}^m = (2m+1) z q_m^m,  (l−m) q_l^m = (2l−1) z q_{l−1}^m − (l+m−1) r² q_{l−2}^m.
//!
//! Every step is a polynomial product, so running it on Taylor jets (`jet`) gives the exact field
//! (gradient) and Jacobian (Hessian of the potential; symmetric and traceless) everywhere, including the
//! origin and the z-axis, where spherical-coordinate codes divide by zero.
//!
//! ## Ordering
//!
//! Coefficient k = l² − 1 + (m + l): l = 1..lmax, m = −l..l; `lmax (lmax + 2)` functions in all.
//! l = 1, m = −1, 0, 1 are the homogeneous fields along −x, −z, +y; l = 2 the first-order gradients:
//! m = −2 ∝ ∇(x² − y²), m = −1 ∝ ∇(xz), m = 0 ∝ ∇(2z² − x² − y²), m = 1 ∝ −∇(yz), m = 2 ∝ ∇(xy).

mod basis;
pub(crate) mod jet;

pub use basis::Basis;

/// The highest degree a [`Basis`] supports: above it the normalising factorials overflow f64.
pub const MAX_LMAX: usize = 60;
pub(crate) use jet::HESSIAN_PAIRS;

/// Number of basis functions for degrees 1..=lmax: lmax (lmax + 2).
pub const fn n_coeffs(lmax: usize) -> usize {
    lmax * (lmax + 2)
}

/// Index of the function of degree `l` (≥ 1) and order `m` (|m| ≤ l) in the coefficient order.
pub const fn index(l: usize, m: i32) -> usize {
    l * l - 1 + (m + l as i32) as usize
}

/// Degree and order (l, m) of coefficient index `k`.
pub fn degree_order(k: usize) -> (usize, i32) {
    let mut l = 1;
    while index(l, l as i32) < k {
        l += 1;
    }
    (l, k as i32 - (l * l - 1) as i32 - l as i32)
}

/// A readable name for a low-order component: the homogeneous direction or the Cartesian gradient it
/// makes, e.g. "l=2,m=2 (dBx/dy = dBy/dx)". Higher degrees get "l=3,m=-1".
pub fn component_name(l: usize, m: i32) -> String {
    let what = match (l, m) {
        (1, -1) => "homogeneous Bx",
        (1, 0) => "homogeneous Bz",
        (1, 1) => "homogeneous By",
        (2, -2) => "diagonal gradient dBx/dx = -dBy/dy",
        (2, -1) => "transverse gradient dBx/dz = dBz/dx",
        (2, 0) => "diagonal gradient dBz/dz = -2 dBx/dx = -2 dBy/dy",
        (2, 1) => "transverse gradient dBy/dz = dBz/dy",
        (2, 2) => "transverse gradient dBx/dy = dBy/dx",
        _ => return format!("l={l},m={m}"),
    };
    format!("l={l},m={m} ({what})")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn index_and_degree_order_are_inverse() {
        let mut k = 0;
        for l in 1..=15 {
            for m in -(l as i32)..=(l as i32) {
                assert_eq!(index(l, m), k);
                assert_eq!(degree_order(k), (l, m));
                k += 1;
            }
        }
        assert_eq!(k, n_coeffs(15));
    }
}
