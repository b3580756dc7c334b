//! Fast evaluation of the basis fields and their Jacobians (the recurrences of the module doc on jets).

use super::jet::{Jet, Jet1, Jet2, HESSIAN_PAIRS};
use super::{index, n_coeffs};
use crate::{Error, Mat3, Vec3, MU0};

/// The regular VSH basis up to degree `lmax`, with its constants precomputed.
///
/// ```
/// use coilcal::{vsh::Basis, Vec3};
/// let basis = Basis::new(2).unwrap();
/// let mut w = vec![Vec3::zeros(); basis.len()];
/// basis.fields(&Vec3::new(0.01, 0.02, -0.03), &mut w);
/// // l = 1, m = -1 is the homogeneous field along -x.
/// assert!((w[0].x + (3e-7f64).sqrt()).abs() < 1e-15);
/// ```
#[derive(Clone, Debug)]
pub struct Basis {
    lmax: usize,
    /// Per (l, m) with 0 ≤ m ≤ l ≤ lmax, packed by m then l: the recurrence weights (a, b) of
    /// q_l^m = a z q_{l−1}^m − b r² q_{l−2}^m.
    recurrence: Vec<(f64, f64)>,
    /// Per coefficient k: the factor −√(μ0/l) N_lm (times (−1)^m for m > 0) applied to q·(C|S).
    scale: Vec<f64>,
}

impl Basis {
    /// The basis for degrees 1..=lmax. Errors if lmax is 0 or above 60 (where factorials overflow f64).
    pub fn new(lmax: usize) -> Result<Self, Error> {
        if lmax == 0 || lmax > super::MAX_LMAX {
            return Err(Error::InvalidOption(format!(
                "lmax must be between 1 and {}, got {lmax}",
                super::MAX_LMAX
            )));
        }
        let mut recurrence = Vec::new();
        for m in 0..=lmax {
            for l in m..=lmax {
                let (a, b) = if l == m {
                    // q_m^m = (2m−1)!!, stored as a in the l == m slot.
                    ((1..=m).map(|i| (2 * i - 1) as f64).product(), 0.0)
                } else {
                    let d = (l - m) as f64;
                    ((2 * l - 1) as f64 / d, (l + m - 1) as f64 / d)
                };
                recurrence.push((a, b));
            }
        }
        let mut scale = vec![0.0; n_coeffs(lmax)];
        for l in 1..=lmax {
            for m in -(l as i32)..=(l as i32) {
                let am = m.unsigned_abs() as usize;
                // (l−|m|)!/(l+|m|)! as a product, stable for large l.
                let ratio: f64 = ((l - am + 1)..=(l + am)).map(|i| 1.0 / i as f64).product();
                let mut n = ((2 * l + 1) as f64 / (4.0 * std::f64::consts::PI) * ratio).sqrt();
                if m != 0 {
                    n *= std::f64::consts::SQRT_2;
                }
                if m > 0 && m % 2 == 1 {
                    n = -n;
                }
                scale[index(l, m)] = -(MU0 / l as f64).sqrt() * n;
            }
        }
        Ok(Basis {
            lmax,
            recurrence,
            scale,
        })
    }

    /// The highest degree.
    pub fn lmax(&self) -> usize {
        self.lmax
    }

    /// Number of basis functions, lmax (lmax + 2).
    pub fn len(&self) -> usize {
        n_coeffs(self.lmax)
    }

    /// Never true: a basis has at least the three homogeneous fields.
    pub fn is_empty(&self) -> bool {
        false
    }

    /// Runs the recurrences on jets at `p` and hands each scaled potential −√(μ0/l) r^l Y_lm to
    /// `emit(k, jet)`; the field w_k is the jet's gradient and its Jacobian the jet's Hessian.
    #[inline(always)]
    fn potentials<J: Jet>(&self, p: [f64; 3], mut emit: impl FnMut(usize, J)) {
        let [x, y, z, r2] = J::coordinates(p);
        let lmax = self.lmax;
        // Sectoral parts (C_m, S_m) = (x + iy)^m, built up as m grows.
        let mut c = J::constant(1.0);
        let mut s = J::constant(0.0);
        let mut packed = 0;
        for m in 0..=lmax {
            if m > 0 {
                let c_next = x.mul(c).lincomb(1.0, y.mul(s), -1.0);
                s = x.mul(s).lincomb(1.0, y.mul(c), 1.0);
                c = c_next;
            }
            let mut q_prev = J::constant(0.0);
            let mut q = J::constant(self.recurrence[packed].0);
            for l in m..=lmax {
                if l > m {
                    let (a, b) = self.recurrence[packed + l - m];
                    let next = if l == m + 1 {
                        z.mul(q).scale(a)
                    } else {
                        z.mul(q).lincomb(a, r2.mul(q_prev), -b)
                    };
                    q_prev = q;
                    q = next;
                }
                if l == 0 {
                    continue;
                }
                if m == 0 {
                    let k = index(l, 0);
                    emit(k, q.scale(self.scale[k]));
                } else {
                    let mi = m as i32;
                    let kc = index(l, -mi);
                    emit(kc, q.mul(c).scale(self.scale[kc]));
                    let ks = index(l, mi);
                    emit(ks, q.mul(s).scale(self.scale[ks]));
                }
            }
            packed += lmax - m + 1;
        }
    }

    /// The basis fields w_k(r) (T per unit coefficient), r relative to the expansion origin (m).
    /// `out` must hold [`len`](Self::len) vectors.
    pub fn fields(&self, r: &Vec3, out: &mut [Vec3]) {
        assert_eq!(
            out.len(),
            self.len(),
            "output length must equal the basis length"
        );
        self.potentials::<Jet1>([r.x, r.y, r.z], |k, j| {
            out[k] = Vec3::new(j.0[1], j.0[2], j.0[3]);
        });
    }

    /// The fields and their Jacobians J_k(r)_ij = ∂(w_k)_i/∂x_j (T/m per unit coefficient); each J_k is
    /// symmetric and traceless.
    pub fn fields_and_jacobians(&self, r: &Vec3, fields: &mut [Vec3], jacobians: &mut [Mat3]) {
        assert_eq!(
            fields.len(),
            self.len(),
            "output length must equal the basis length"
        );
        assert_eq!(
            jacobians.len(),
            self.len(),
            "output length must equal the basis length"
        );
        self.potentials::<Jet2>([r.x, r.y, r.z], |k, j| {
            fields[k] = Vec3::new(j.g[0], j.g[1], j.g[2]);
            let mut m = Mat3::zeros();
            for (n, &(a, b)) in HESSIAN_PAIRS.iter().enumerate() {
                m[(a, b)] = j.h[n];
                m[(b, a)] = j.h[n];
            }
            jacobians[k] = m;
        });
    }

    /// The projections n·w_k(r) of every basis field on the unit axis `n`: one row of the mapping
    /// matrix S of Eq. 4.
    pub fn projections(&self, r: &Vec3, n: &Vec3, out: &mut [f64]) {
        assert_eq!(
            out.len(),
            self.len(),
            "output length must equal the basis length"
        );
        self.potentials::<Jet1>([r.x, r.y, r.z], |k, j| {
            out[k] = n.x * j.0[1] + n.y * j.0[2] + n.z * j.0[3];
        });
    }
}
