//! The variance components of the self-calibration's residual (module doc of
//! [`super`], "Uncertainty"): the white noise's σ₀², the omitted fields' τ² and the designed
//! currents' κ², estimated together when both error terms are counted.
//!
//! The weighted residuals at the minimum are ρ = (I − P)(ε + τ F_t ξ_t + κ F_i ξ_i), P the
//! projection onto the Jacobian's columns (Jᵀρ = 0 there). The current errors live in a small
//! subspace: their residual is (I − P) F_i ξ_i, in the span of Ũ_i = (I − P) F_i (one column per
//! designed excitation and coil, against hundreds of residual degrees of freedom). Split the
//! residual by the projection Π_i onto that span, ‖Π_i ρ‖² = bᵀ C⁺ b with b = Ũ_iᵀ ρ = F_iᵀ ρ −
//! Z_iᵀ Jᵀ ρ (= F_iᵀ ρ at the minimum, Jᵀρ = 0) and C = Ũ_iᵀ Ũ_i = F_iᵀ F_i − G_iᵀ H⁻¹ G_i. The rest, ρ_⊥ = (I − Π_i) ρ, holds no
//! current error at all:
//!
//! E‖ρ_⊥‖² = σ₀² (n − p − m_i) + τ² (R_t − R_ti),  E‖Π_i ρ‖² = σ₀² m_i + τ² R_ti + κ² R_i,
//!
//! m_i = rank C, R_t = tr((I − P) F_t F_tᵀ) as before, R_ti = ‖Π_i (I − P) F_t‖²_F =
//! tr(C_ti C⁺ C_tiᵀ), C_ti = Ũ_tᵀ Ũ_i = F_tᵀ F_i − G_tᵀ H⁻¹ G_i, and R_i = tr C. With the noise at
//! its known scale (σ₀² = 1) in both, the first gives τ² (at most 1, the extrapolated spectrum,
//! as before) free of the currents, the second κ² (at least 1, the declared size) given τ², and
//! σ₀² = max(1, (ρᵀρ − τ² R_t − κ² R_i)/(n − p)) keeps what else the residual holds. So a
//! current error's residual is never taken as truncation (the failure the earlier rule, κ² first
//! and τ² = 0, avoided by dropping the truncation term), and the truncation's is not taken as the
//! currents'. These are moment estimates on the two known structures, one quadratic form each.

use nalgebra::{DMatrix, DVector};

use super::{CurrentCols, TailTerm, Term};

/// σ₀², τ², κ² and the residual shares.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) struct Components {
    /// The white noise's factor on the declared variances (≥ 1).
    pub sigma2: f64,
    /// The omitted fields' scale on their extrapolated spectrum (0..=1).
    pub tau2: f64,
    /// The current errors' scale on their declared variance (≥ 1 where counted, else 0).
    pub kappa2: f64,
}

/// The components for known standard errors (σ₀ = 1 their scale): `rss` = ρᵀρ with `dof` = n − p,
/// the truncation's term if counted, the currents' columns and term if counted.
pub(super) fn estimate(
    rss: f64,
    dof: usize,
    tail: Option<&TailTerm>,
    current: Option<(&CurrentCols, &Term)>,
) -> Components {
    let dof_f = dof as f64;
    let excess = (rss - dof_f).max(0.0);
    let tail = tail.filter(|t| t.term.resid > 0.0);
    let current = current.filter(|(_, t)| t.resid > 0.0);
    match (tail, current) {
        (None, None) => Components {
            sigma2: (rss / dof_f).max(1.0),
            tau2: 0.0,
            kappa2: 0.0,
        },
        (Some(t), None) => {
            let r_t = t.term.resid;
            let tau2 = (excess / r_t).min(1.0);
            Components {
                sigma2: ((rss - tau2 * r_t) / dof_f).max(1.0),
                tau2,
                kappa2: 0.0,
            }
        }
        (None, Some((_, ti))) => {
            let kappa2 = (excess / ti.resid).max(1.0);
            Components {
                sigma2: ((rss - kappa2 * ti.resid) / dof_f).max(1.0),
                tau2: 0.0,
                kappa2,
            }
        }
        (Some(t), Some((cols, ti))) => joint(rss, dof, t, cols, ti),
    }
}

/// Both terms: the split of the residual by the current errors' span (module doc).
fn joint(rss: f64, dof: usize, t: &TailTerm, cols: &CurrentCols, ti: &Term) -> Components {
    let dof_f = dof as f64;
    // C = Ũ_iᵀ Ũ_i, symmetrised; its range by the eigenvalues above a relative floor.
    let c = {
        let g = &cols.gram - ti.gram_through_fit(ti);
        (&g + g.transpose()) * 0.5
    };
    let n_cols = c.nrows();
    let eig = c.symmetric_eigen();
    let top = eig.eigenvalues.iter().fold(0.0f64, |a, &x| a.max(x));
    let keep: Vec<usize> = (0..eig.eigenvalues.len())
        .filter(|&i| eig.eigenvalues[i] > 1e-10 * top)
        .collect();
    let m_i = keep.len();
    // Whitened range: columns q_k / √λ_k, so that ‖Wᵀ v‖² = vᵀ C⁺ v.
    let w = DMatrix::from_fn(n_cols, m_i, |r, k| {
        eig.eigenvectors[(r, keep[k])] / eig.eigenvalues[keep[k]].sqrt()
    });
    let proj_i: DVector<f64> = w.transpose() * &cols.proj;
    let rss_i = proj_i.norm_squared().min(rss);
    let r_ti = match &t.cross {
        Some(cross) => {
            let c_ti = cross - t.term.gram_through_fit(ti);
            (c_ti * &w).norm_squared().min(t.term.resid)
        }
        None => 0.0,
    };
    let r_perp = t.term.resid - r_ti;
    let dof_perp = dof.saturating_sub(m_i) as f64;
    let tau2 = if r_perp > 0.0 {
        ((rss - rss_i - dof_perp) / r_perp).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let kappa2 = ((rss_i - m_i as f64 - tau2 * r_ti) / ti.resid).max(1.0);
    Components {
        sigma2: ((rss - tau2 * t.term.resid - kappa2 * ti.resid) / dof_f).max(1.0),
        tau2,
        kappa2,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    /// A dense error term F through a dense fit J: G = JᵀF, Z = (JᵀJ)⁻¹G, tr((I − P) F Fᵀ).
    fn term(j: &DMatrix<f64>, h_inv: &DMatrix<f64>, f: &DMatrix<f64>) -> Term {
        let g_b = j.transpose() * f;
        let z_b = h_inv * &g_b;
        Term {
            resid: f.norm_squared() - g_b.dot(&z_b),
            g_b,
            g_g: Vec::new(),
            z_b,
            z_g: Vec::new(),
        }
    }

    /// Residuals ρ = (I − P)(ε + τ F_t ξ_t + κ F_i ξ_i) of a known structure, drawn 400 times: the
    /// joint estimate recovers τ² = 0.3 and κ² = 4 on average (0.297 and 4.06; asserted within
    /// 6 %), where the truncation's residual is 2/3 of the current errors'; the rule that gives the
    /// currents the whole excess (κ² = excess/R_i, τ² = 0) makes κ² 6.7.
    #[test]
    fn the_split_recovers_both_components() {
        let (n, p, mt, mi) = (600, 40, 80, 24);
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut normal = || -> f64 { rng.sample(rand_distr::StandardNormal) };
        let j = DMatrix::from_fn(n, p, |_, _| normal());
        // The truncation smooth over all rows, each current error on a block of 25 rows (its
        // excitation's channels).
        let ft = DMatrix::from_fn(n, mt, |r, c| {
            0.25 * normal() + 0.1 * ((r * (c + 1)) as f64 * 0.01).sin()
        });
        let fi = DMatrix::from_fn(n, mi, |r, c| if r / 25 == c { 0.8 * normal() } else { 0.0 });
        let h_inv = (j.transpose() * &j).try_inverse().unwrap();
        let (tt, ti) = (term(&j, &h_inv, &ft), term(&j, &h_inv, &fi));
        let tail = TailTerm {
            term: tt,
            cross: Some(ft.transpose() * &fi),
        };
        let proj_out = DMatrix::<f64>::identity(n, n) - &j * &h_inv * j.transpose();
        let (tau2, kappa2): (f64, f64) = (0.3, 4.0);
        let (mut sum, mut sum_old) = ([0.0; 2], 0.0);
        let trials = 400;
        for _ in 0..trials {
            let e = DVector::from_fn(n, |_, _| normal());
            let xt = DVector::from_fn(mt, |_, _| normal());
            let xi = DVector::from_fn(mi, |_, _| normal());
            let rho = &proj_out * (e + &ft * xt * tau2.sqrt() + &fi * xi * kappa2.sqrt());
            let cols = CurrentCols {
                entries: Vec::new(),
                x: DMatrix::zeros(0, 0),
                gram: fi.transpose() * &fi,
                proj: fi.transpose() * &rho,
            };
            let rss = rho.norm_squared();
            let c = estimate(rss, n - p, Some(&tail), Some((&cols, &ti)));
            sum[0] += c.tau2;
            sum[1] += c.kappa2;
            sum_old += (rss - (n - p) as f64) / ti.resid;
        }
        let (t, k, old) = (
            sum[0] / trials as f64,
            sum[1] / trials as f64,
            sum_old / trials as f64,
        );
        eprintln!(
            "mean tau2 {t:.3} (true {tau2}), kappa2 {k:.3} (true {kappa2}); kappa2 taking the whole excess {old:.3}; \
             R_t {:.1}, R_i {:.1}",
            tail.term.resid, ti.resid
        );
        assert!((t / tau2 - 1.0).abs() < 0.06, "tau2 {t}");
        assert!((k / kappa2 - 1.0).abs() < 0.06, "kappa2 {k}");
        assert!(
            old > 1.1 * kappa2,
            "the old rule should overstate kappa2: {old}"
        );
    }
}
