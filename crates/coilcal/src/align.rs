//! Rigid and similarity alignment of corresponding point sets (Umeyama 1991; Horn 1987), used to
//! compare estimated geometry (sensor or dipole positions) with known geometry.
//!
//! # Maths
//!
//! Given corresponding points x_i (source) and y_i (target), i = 1..n, find the rotation R
//! (det R = +1), translation t and scale c > 0 minimising
//!
//! ```text
//! e²(R, t, c) = 1/n Σ_i |y_i − (c R x_i + t)|² .
//! ```
//!
//! With the centroids μ_x, μ_y, the source variance σ_x² = 1/n Σ|x_i − μ_x|² and the
//! cross-covariance
//!
//! ```text
//! Σ_xy = 1/n Σ_i (y_i − μ_y)(x_i − μ_x)ᵀ = U D Vᵀ     (SVD, D = diag(d₁ ≥ d₂ ≥ d₃ ≥ 0)),
//! ```
//!
//! the optimum is (Umeyama 1991, Theorem and Eqs. 40–42)
//!
//! ```text
//! R = U S Vᵀ,    c = tr(D S) / σ_x²,    t = μ_y − c R μ_x,
//! S = diag(1, 1, det(U) det(V)) .
//! ```
//!
//! The sign correction S is what makes R a proper rotation: U Vᵀ alone is the best *orthogonal*
//! matrix and is a reflection (det −1) when the data are better matched by a mirror image — e.g. the
//! target is a reflected copy of the source, or noise flips the sign of a small d₃. Umeyama's
//! condition (S = I if det Σ_xy ≥ 0, else diag(1, 1, −1), and for rank Σ_xy = 2 the test on
//! det(U) det(V)) reduces to the single rule above, because det Σ_xy = det U · det D · det V with
//! det D ≥ 0. Flipping the axis of the *smallest* singular value costs the least, 2 d₃.
//!
//! For a rigid fit (`with_scale = false`) c = 1 and the same R and t are optimal. The reported
//! residual is the root-mean-square distance e = √(1/n Σ|y_i − (c R x_i + t)|²).
//!
//! The rotation is unique only when rank Σ_xy ≥ 2, i.e. when neither set is collinear. Three or more
//! non-collinear points determine it (three points are always coplanar, which is enough).
//!
//! # Numerics
//!
//! The SVD is the implicit-shift Golub–Kahan one of a 3×3 dynamic matrix (backward stable), not
//! nalgebra's special 3×3 path, which goes through the eigenvectors of ΣᵀΣ and squares the condition.
//! A set counts as collinear when the second singular value of its centred n×3 coordinate matrix is
//! below [`COLLINEAR_TOLERANCE`] times the first, i.e. when all points lie within that fraction of
//! the set's extent from one line.
//!
//! # References
//!
//! - S. Umeyama, "Least-squares estimation of transformation parameters between two point
//!   patterns", IEEE Trans. PAMI 13(4), 376–380 (1991).
//! - B. K. P. Horn, "Closed-form solution of absolute orientation using unit quaternions",
//!   J. Opt. Soc. Am. A 4(4), 629–642 (1987).

use nalgebra::{DMatrix, Dyn, SVD};

use crate::{Error, Mat3, Vec3};

/// Relative width (second / first singular value of the centred coordinates) below which a point
/// set is treated as collinear.
pub const COLLINEAR_TOLERANCE: f64 = 1e-9;

/// A similarity transform p ↦ c R p + t, the result of [`umeyama`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Proper rotation R (orthonormal, det +1).
    pub rotation: Mat3,
    /// Translation t (m).
    pub translation: Vec3,
    /// Scale c (1 for a rigid fit).
    pub scale: f64,
    /// Root-mean-square distance between the mapped source and the target points (m).
    pub rms: f64,
}

impl Similarity {
    /// The identity transform (rms 0).
    pub fn identity() -> Self {
        Similarity {
            rotation: Mat3::identity(),
            translation: Vec3::zeros(),
            scale: 1.0,
            rms: 0.0,
        }
    }

    /// Maps a point: c R p + t.
    pub fn apply(&self, p: &Vec3) -> Vec3 {
        self.rotation * p * self.scale + self.translation
    }

    /// Maps a direction (e.g. a sensor axis or a dipole moment): R d, neither scaled nor translated.
    pub fn rotate(&self, d: &Vec3) -> Vec3 {
        self.rotation * d
    }

    /// The inverse transform p ↦ Rᵀ (p − t) / c, with the same `rms` (measured in the target frame).
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose();
        Similarity {
            rotation: rt,
            translation: -(rt * self.translation) / self.scale,
            scale: 1.0 / self.scale,
            rms: self.rms,
        }
    }

    /// The rotation angle (rad, 0..π): acos((tr R − 1)/2).
    pub fn angle(&self) -> f64 {
        (0.5 * (self.rotation.trace() - 1.0))
            .clamp(-1.0, 1.0)
            .acos()
    }

    /// Distances |y_i − (c R x_i + t)| (m), per point pair; pairs beyond the shorter slice are ignored.
    pub fn distances(&self, source: &[Vec3], target: &[Vec3]) -> Vec<f64> {
        source
            .iter()
            .zip(target)
            .map(|(x, y)| (y - self.apply(x)).norm())
            .collect()
    }
}

/// The least-squares similarity (or, with `with_scale = false`, rigid) transform mapping `source`
/// onto `target`, point i onto point i; see the module docs.
///
/// # Errors
/// - [`Error::Inconsistent`] if the slices differ in length;
/// - [`Error::NotEnoughData`] for fewer than 3 points;
/// - [`Error::InvalidOption`] if a coordinate is not finite;
/// - [`Error::Unidentifiable`] if either set is collinear (or all points coincide), so the rotation
///   about the line is undetermined;
/// - [`Error::Numerical`] if the SVD does not converge.
pub fn umeyama(source: &[Vec3], target: &[Vec3], with_scale: bool) -> Result<Similarity, Error> {
    if source.len() != target.len() {
        return Err(Error::Inconsistent(format!(
            "umeyama: {} source points but {} target points; give corresponding pairs",
            source.len(),
            target.len()
        )));
    }
    let n = source.len();
    if n < 3 {
        return Err(Error::NotEnoughData(format!(
            "umeyama: {n} point pairs, at least 3 non-collinear ones are needed"
        )));
    }
    if let Some(i) = source
        .iter()
        .chain(target)
        .position(|p| !p.iter().all(|v| v.is_finite()))
    {
        let (which, k) = if i < n {
            ("source", i)
        } else {
            ("target", i - n)
        };
        return Err(Error::InvalidOption(format!(
            "umeyama: {which} point {k} has a non-finite coordinate"
        )));
    }

    let inv_n = 1.0 / n as f64;
    let mu_x = source.iter().sum::<Vec3>() * inv_n;
    let mu_y = target.iter().sum::<Vec3>() * inv_n;
    check_not_collinear(source, &mu_x, "source")?;
    check_not_collinear(target, &mu_y, "target")?;

    let mut sigma = Mat3::zeros();
    let mut var_x = 0.0;
    for (x, y) in source.iter().zip(target) {
        let dx = x - mu_x;
        let dy = y - mu_y;
        sigma += dy * dx.transpose();
        var_x += dx.norm_squared();
    }
    sigma *= inv_n;
    var_x *= inv_n;

    let (u, d, v_t) = svd3(&sigma)?;
    if d[1] <= 1e-12 * d[0] {
        return Err(Error::Unidentifiable(format!(
            "umeyama: the cross-covariance has rank < 2 (singular values {:.3e}, {:.3e}, {:.3e}); \
             the point sets do not correspond in a way that fixes the rotation",
            d[0], d[1], d[2]
        )));
    }
    let s3 = if u.determinant() * v_t.determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    let s = Vec3::new(1.0, 1.0, s3);
    let rotation = u * Mat3::from_diagonal(&s) * v_t;
    let scale = if with_scale { d.dot(&s) / var_x } else { 1.0 };
    let translation = mu_y - rotation * mu_x * scale;
    let mut t = Similarity {
        rotation,
        translation,
        scale,
        rms: 0.0,
    };
    let sum2: f64 = source
        .iter()
        .zip(target)
        .map(|(x, y)| (y - t.apply(x)).norm_squared())
        .sum();
    t.rms = (sum2 * inv_n).sqrt();
    Ok(t)
}

/// The least-squares rigid transform mapping a small rigid body's `source` points and unit axes
/// onto `target`'s, point i and axis i onto point i and axis i: with a length ℓ = `axis_length`,
///
/// ```text
/// min over R, t of  Σ_i |y_i − (R x_i + t)|² + ℓ² Σ_i |m_i − R n_i|²,
/// ```
///
/// x_i, n_i the source points and axes, y_i, m_i the target's. For any R the best t is
/// μ_y − R μ_x, and what is left is Kabsch's problem on the cross-covariance
/// Σ = Σ_i (y_i − μ_y)(x_i − μ_x)ᵀ + ℓ² Σ_i m_i n_iᵀ, solved as in [`umeyama`] (R = U S Vᵀ). A
/// rotation of θ then costs as much at the axes as at points ℓ from the centroid. The axes fix the
/// rotation where the points cannot: three collinear channels of a triaxial fluxgate with their
/// three axes determine it fully. `rms` is the RMS point distance.
///
/// # Errors
/// - [`Error::Inconsistent`] if the four slices differ in length, or is empty;
/// - [`Error::InvalidOption`] for a non-finite coordinate or `axis_length`, or `axis_length` ≤ 0;
/// - [`Error::Unidentifiable`] if Σ has rank < 2 (e.g. one point with one axis), so the rotation is
///   undetermined;
/// - [`Error::Numerical`] if the SVD does not converge.
pub fn rigid_with_axes(
    source: &[Vec3],
    source_axes: &[Vec3],
    target: &[Vec3],
    target_axes: &[Vec3],
    axis_length: f64,
) -> Result<Similarity, Error> {
    let n = source.len();
    if n == 0 || [source_axes.len(), target.len(), target_axes.len()] != [n; 3] {
        return Err(Error::Inconsistent(format!(
            "rigid_with_axes: {n} source points, {} source axes, {} target points and {} target \
             axes; give at least one corresponding point and axis each",
            source_axes.len(),
            target.len(),
            target_axes.len()
        )));
    }
    if !(axis_length.is_finite() && axis_length > 0.0) {
        return Err(Error::InvalidOption(format!(
            "rigid_with_axes: the axis length must be finite and positive, got {axis_length}"
        )));
    }
    if [source, source_axes, target, target_axes]
        .iter()
        .any(|s| s.iter().any(|p| !p.iter().all(|v| v.is_finite())))
    {
        return Err(Error::InvalidOption(
            "rigid_with_axes: a point or axis has a non-finite coordinate".into(),
        ));
    }
    let inv_n = 1.0 / n as f64;
    let mu_x = source.iter().sum::<Vec3>() * inv_n;
    let mu_y = target.iter().sum::<Vec3>() * inv_n;
    let l2 = axis_length * axis_length;
    let mut sigma = Mat3::zeros();
    for i in 0..n {
        sigma += (target[i] - mu_y) * (source[i] - mu_x).transpose();
        sigma += target_axes[i] * source_axes[i].transpose() * l2;
    }
    let (u, d, v_t) = svd3(&sigma)?;
    if d[1] <= 1e-12 * d[0] {
        return Err(Error::Unidentifiable(format!(
            "rigid_with_axes: the cross-covariance has rank < 2 (singular values {:.3e}, {:.3e}, \
             {:.3e}); the points and axes do not fix the rotation",
            d[0], d[1], d[2]
        )));
    }
    let s3 = if u.determinant() * v_t.determinant() < 0.0 {
        -1.0
    } else {
        1.0
    };
    let rotation = u * Mat3::from_diagonal(&Vec3::new(1.0, 1.0, s3)) * v_t;
    let mut t = Similarity {
        rotation,
        translation: mu_y - rotation * mu_x,
        scale: 1.0,
        rms: 0.0,
    };
    let sum2: f64 = source
        .iter()
        .zip(target)
        .map(|(x, y)| (y - t.apply(x)).norm_squared())
        .sum();
    t.rms = (sum2 * inv_n).sqrt();
    Ok(t)
}

/// Errors unless the points, centred on `mu`, span at least a plane.
fn check_not_collinear(points: &[Vec3], mu: &Vec3, which: &str) -> Result<(), Error> {
    let centred = DMatrix::from_fn(points.len(), 3, |i, j| points[i][j] - mu[j]);
    let svd = centred
        .try_svd(false, false, f64::EPSILON, 0)
        .ok_or_else(|| {
            Error::Numerical(format!(
                "umeyama: SVD of the {which} points did not converge"
            ))
        })?;
    let mut sv: Vec<f64> = svd.singular_values.iter().copied().collect();
    sv.sort_by(|a, b| b.total_cmp(a));
    if sv[0] <= 0.0 {
        return Err(Error::Unidentifiable(format!(
            "umeyama: all {which} points coincide; the rotation is undetermined"
        )));
    }
    if sv[1] <= COLLINEAR_TOLERANCE * sv[0] {
        return Err(Error::Unidentifiable(format!(
            "umeyama: the {which} points are collinear (relative width {:.1e}); the rotation about \
             their line is undetermined — add a point off the line",
            sv[1] / sv[0]
        )));
    }
    Ok(())
}

/// SVD of a 3×3 matrix by the general (Golub–Kahan) algorithm, singular values in descending order.
fn svd3(m: &Mat3) -> Result<(Mat3, Vec3, Mat3), Error> {
    let dm = DMatrix::from_fn(3, 3, |i, j| m[(i, j)]);
    let svd: SVD<f64, Dyn, Dyn> =
        SVD::try_new(dm, true, true, f64::EPSILON, 0).ok_or_else(|| {
            Error::Numerical("umeyama: SVD of the cross-covariance did not converge".into())
        })?;
    let (Some(u), Some(v_t)) = (svd.u.as_ref(), svd.v_t.as_ref()) else {
        return Err(Error::Numerical(
            "umeyama: SVD returned no singular vectors".into(),
        ));
    };
    let mut order = [0usize, 1, 2];
    order.sort_by(|&a, &b| svd.singular_values[b].total_cmp(&svd.singular_values[a]));
    let mut uu = Mat3::zeros();
    let mut vv = Mat3::zeros();
    let mut d = Vec3::zeros();
    for (k, &o) in order.iter().enumerate() {
        d[k] = svd.singular_values[o];
        uu.set_column(k, &u.fixed_view::<3, 1>(0, o));
        vv.set_row(k, &v_t.fixed_view::<1, 3>(o, 0));
    }
    Ok((uu, d, vv))
}
