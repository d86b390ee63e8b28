//! IMU alignment: the rotation from each IMU's own axes into a body-segment frame, estimated
//! from the sensor's signals alone, so that where and which way round a sensor is strapped on
//! does not change what the network sees.
//!
//! The segment frame (shank, or foot for an insole's IMU):
//! * `z`: up, the direction of the specific force while standing still (gravity, from runs of
//!   ≥ 0.5 s where the gyro is quiet and `|acc| ≈ g`; without any, the mean of all frames);
//! * `x`: the swing axis, the principal axis of the angular velocity during walking (PCA of the
//!   gyro over the frames with motion), projected on the plane normal to `z`, with its sign
//!   chosen so that the swing (the largest rotations of a walking leg, forward) is positive:
//!   the sign of `Σ |ω|² (ω · x)` (when that asymmetry is too weak to tell, the sign that makes
//!   the axis's largest sensor component positive);
//! * `y = z × x` (a right-handed frame; with `x` pointing to the wearer's right, `y` forward).
//!
//! Both legs get the same convention (forward swing is `+x` rotation on either side), so a
//! sensor strapped upside down, rotated about the segment, or swapped between the legs' straps
//! gives the same segment-frame signal. A *mirrored* sensor (one axis negated: a left-handed
//! frame) is not a rotation and is not undone.
//!
//! How it is used (decided for the live predictor, which cannot see the future): the rotation
//! is a **calibration** of a wearer's session, estimated from a recording of quiet standing and
//! a few steps ([`estimate`]), stored in the model file's metadata (`align.rotations`, one per
//! IMU site) and folded by [`crate::model::Model`] into the input normalisation and the LSTM's
//! input weights, so the streaming [`crate::lstm::Predictor`] applies it at no cost per frame.
//! The trainer estimates one per training trial; a model carries the mean rotation of its
//! training trials (right for the same wearer with the same straps) until
//! [`crate::model::Model::with_calibration`] gives it the wearer's own.

use nalgebra::{Matrix3, SymmetricEigen, Vector3};

/// Standard gravity, m/s².
pub const GRAVITY: f64 = 9.80665;

/// A rotation matrix, row-major: `v_segment = R · v_sensor`.
pub type Rotation = [[f32; 3]; 3];

/// The identity rotation (a sensor already in the segment frame).
pub const IDENTITY: Rotation = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];

/// Thresholds of the estimate.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AlignConfig {
    /// A frame is still when `|gyr| <` this, rad/s …
    pub still_gyr: f64,
    /// … and `| |acc| - g | <` this, m/s².
    pub still_acc: f64,
    /// A frame is in motion (used for the swing axis) when `|gyr| >` this, rad/s.
    pub motion_gyr: f64,
    /// Fewest frames of each kind for an estimate.
    pub min_frames: usize,
    /// Still frames count for gravity only in runs of at least this many (quiet standing, not
    /// the brief pauses of a tilted shank in walking).
    pub min_still_run: usize,
    /// The swing's asymmetry `|Σ |ω|² (ω · x)|` must reach this share of `Σ |ω|³` to decide
    /// the axis sign.
    pub sign_margin: f64,
}

impl Default for AlignConfig {
    fn default() -> Self {
        Self {
            still_gyr: 0.3,
            still_acc: 1.0,
            motion_gyr: 1.0,
            min_frames: 20,
            min_still_run: 50,
            sign_margin: 0.3,
        }
    }
}

/// Why a rotation could not be estimated.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum AlignError {
    #[error("no frames")]
    Empty,
    #[error(
        "only {found} frames with |gyr| > {motion_gyr} rad/s (need {need}): no walking to find the swing axis"
    )]
    NoMotion {
        found: usize,
        need: usize,
        motion_gyr: f64,
    },
    #[error("the acceleration averages to zero: no gravity direction")]
    NoGravity,
    #[error("the swing axis is parallel to gravity: not a walking leg")]
    Degenerate,
}

/// What was estimated for one IMU site.
#[derive(Debug, Clone, PartialEq)]
pub struct Estimate {
    pub rotation: Rotation,
    /// Still frames used for gravity (0: the mean of all frames was used).
    pub still_frames: usize,
    /// Frames with motion used for the swing axis.
    pub motion_frames: usize,
    /// Share of the horizontal gyro variance along the swing axis (1: a pure hinge).
    pub axis_share: f64,
    /// Whether the swing's asymmetry decided the axis sign (otherwise a fixed rule of the
    /// sensor's axes did).
    pub sign_resolved: bool,
}

/// Estimates the sensor → segment rotation of one IMU site from its frames
/// (`[acc_x, acc_y, acc_z, gyr_x, gyr_y, gyr_z]`, m/s² and rad/s).
pub fn estimate<'a>(
    frames: impl IntoIterator<Item = &'a [f32]>,
    cfg: &AlignConfig,
) -> Result<Estimate, AlignError> {
    let mut acc_all = Vector3::<f64>::zeros();
    let mut acc_still = Vector3::<f64>::zeros();
    let (mut n_all, mut n_still, mut n_motion) = (0usize, 0usize, 0usize);
    let mut cov = Matrix3::<f64>::zeros();
    let mut skew = Vector3::<f64>::zeros();
    let mut cube = 0f64;
    let mut run = (Vector3::<f64>::zeros(), 0usize);
    for f in frames {
        let a = Vector3::new(f[0] as f64, f[1] as f64, f[2] as f64);
        let w = Vector3::new(f[3] as f64, f[4] as f64, f[5] as f64);
        let wn = w.norm();
        acc_all += a;
        n_all += 1;
        if wn < cfg.still_gyr && (a.norm() - GRAVITY).abs() < cfg.still_acc {
            run.0 += a;
            run.1 += 1;
        } else {
            if run.1 >= cfg.min_still_run {
                acc_still += run.0;
                n_still += run.1;
            }
            run = (Vector3::zeros(), 0);
        }
        if wn > cfg.motion_gyr {
            cov += w * w.transpose();
            skew += w * (wn * wn);
            cube += wn * wn * wn;
            n_motion += 1;
        }
    }
    if run.1 >= cfg.min_still_run {
        acc_still += run.0;
        n_still += run.1;
    }
    if n_all == 0 {
        return Err(AlignError::Empty);
    }
    if n_motion < cfg.min_frames {
        return Err(AlignError::NoMotion {
            found: n_motion,
            need: cfg.min_frames,
            motion_gyr: cfg.motion_gyr,
        });
    }
    let (g, still_frames) = if n_still > 0 {
        (acc_still, n_still)
    } else {
        (acc_all, 0)
    };
    let up = g.try_normalize(1e-9).ok_or(AlignError::NoGravity)?;
    let p = Matrix3::identity() - up * up.transpose();
    let horiz = p * cov * p;
    let eig = SymmetricEigen::new(horiz);
    let (k, &top) = eig
        .eigenvalues
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .ok_or(AlignError::Degenerate)?;
    let trace = horiz.trace();
    if !(top > 0.0 && trace > 0.0) {
        return Err(AlignError::Degenerate);
    }
    let v: Vector3<f64> = eig.eigenvectors.column(k).into_owned();
    let mut x = (p * v).try_normalize(1e-9).ok_or(AlignError::Degenerate)?;
    let sign_resolved = x.dot(&skew).abs() >= cfg.sign_margin * cube;
    let flip = if sign_resolved {
        x.dot(&skew) < 0.0
    } else {
        // a symmetric swing says nothing: a fixed rule of the sensor's own axes (the largest
        // component of the axis is positive), so the same mounting always gets the same frame
        x[x.iamax()] < 0.0
    };
    if flip {
        x = -x;
    }
    let y = up.cross(&x);
    let rows = [x, y, up];
    let mut rotation = IDENTITY;
    for (r, v) in rotation.iter_mut().zip(rows) {
        *r = [v.x as f32, v.y as f32, v.z as f32];
    }
    Ok(Estimate {
        rotation,
        still_frames,
        motion_frames: n_motion,
        axis_share: top / trace,
        sign_resolved,
    })
}

/// Applies `r` to one site's six channels in place (acceleration and angular velocity).
pub fn rotate_site(r: &Rotation, site: &mut [f32]) {
    for base in [0, 3] {
        let v = [site[base], site[base + 1], site[base + 2]];
        for (i, row) in r.iter().enumerate() {
            site[base + i] = row[0] * v[0] + row[1] * v[1] + row[2] * v[2];
        }
    }
}

/// Applies one rotation per site to a row of `6 × sites` channels in place.
pub fn rotate_row(rotations: &[Rotation], row: &mut [f32]) {
    for (r, site) in rotations.iter().zip(row.chunks_exact_mut(6)) {
        rotate_site(r, site);
    }
}

/// The product `a · b`.
pub fn compose(a: &Rotation, b: &Rotation) -> Rotation {
    let (ma, mb) = (to_matrix(a), to_matrix(b));
    from_matrix(&(ma * mb))
}

/// The rotation of `angle` rad about the unit `axis`.
pub fn axis_angle(axis: [f64; 3], angle: f64) -> Rotation {
    let ax = nalgebra::Unit::new_normalize(Vector3::new(axis[0], axis[1], axis[2]));
    let r = nalgebra::Rotation3::from_axis_angle(&ax, angle);
    from_matrix(r.matrix())
}

/// The chordal mean of rotations (the nearest rotation to their average matrix), or `None`
/// for an empty list or a degenerate average.
pub fn mean_rotation(rs: &[Rotation]) -> Option<Rotation> {
    if rs.is_empty() {
        return None;
    }
    let sum: Matrix3<f64> = rs.iter().map(to_matrix).sum();
    let svd = sum.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    if svd.singular_values.min() < 1e-9 {
        return None;
    }
    let mut d = Matrix3::identity();
    if (u * vt).determinant() < 0.0 {
        d[(2, 2)] = -1.0;
    }
    Some(from_matrix(&(u * d * vt)))
}

/// The angle between two rotations, rad.
pub fn angle_between(a: &Rotation, b: &Rotation) -> f64 {
    let m = to_matrix(a) * to_matrix(b).transpose();
    ((m.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos()
}

/// Whether `r` is a proper rotation (orthonormal, determinant +1) within `tol`.
pub fn is_rotation(r: &Rotation, tol: f64) -> bool {
    let m = to_matrix(r);
    let e = m * m.transpose() - Matrix3::identity();
    r.iter().flatten().all(|v| v.is_finite())
        && e.amax() < tol
        && (m.determinant() - 1.0).abs() < tol
}

fn to_matrix(r: &Rotation) -> Matrix3<f64> {
    Matrix3::from_fn(|i, j| r[i][j] as f64)
}

fn from_matrix(m: &Matrix3<f64>) -> Rotation {
    let mut r = IDENTITY;
    for (i, row) in r.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = m[(i, j)] as f32;
        }
    }
    r
}

#[cfg(test)]
pub(crate) mod testing {
    use super::*;

    /// A crude walking shank in its own frame: standing, then a 1 Hz gait whose swing is a
    /// large positive `x` rotation and whose stance a slower negative one.
    pub(crate) fn walk(frames: usize) -> Vec<[f32; 6]> {
        (0..frames)
            .map(|k| {
                let t = k as f64 / 100.0;
                if t < 2.0 {
                    return [0.05, -0.02, GRAVITY as f32, 0.01, -0.01, 0.0];
                }
                let ph = (t - 2.0).fract();
                let wx = if ph < 0.4 {
                    5.0 * (std::f64::consts::PI * ph / 0.4).sin()
                } else {
                    -1.2 * (std::f64::consts::PI * (ph - 0.4) / 0.6).sin()
                };
                let wz = 0.3 * (2.0 * std::f64::consts::PI * ph).cos();
                let tilt = 0.4 * (2.0 * std::f64::consts::PI * ph).sin();
                [
                    0.3 * tilt as f32,
                    (GRAVITY * tilt.sin() + 2.0 * wx) as f32,
                    (GRAVITY * tilt.cos()) as f32,
                    wx as f32,
                    (0.3 * (2.0 * std::f64::consts::PI * ph + 1.0).sin()) as f32,
                    wz as f32,
                ]
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::testing::walk;
    use super::*;

    fn mounted(frames: &[[f32; 6]], r: &Rotation) -> Vec<[f32; 6]> {
        frames
            .iter()
            .map(|f| {
                let mut g = *f;
                rotate_site(r, &mut g);
                g
            })
            .collect()
    }

    fn est(frames: &[[f32; 6]]) -> Estimate {
        estimate(frames.iter().map(|f| &f[..]), &AlignConfig::default()).unwrap()
    }

    #[test]
    fn a_sensor_in_the_segment_frame_gets_about_the_identity() {
        let e = est(&walk(1200));
        assert!(is_rotation(&e.rotation, 1e-5));
        let a = angle_between(&e.rotation, &IDENTITY);
        assert!(a < 0.1, "angle {a}"); // the off-axis gyro of this gait tilts its PCA axis a little
        assert!(e.still_frames >= 190 && e.motion_frames > 100);
    }

    #[test]
    fn upside_down_and_turned_sensors_give_the_same_segment_signal() {
        let base = walk(1200);
        let reference = est(&base).rotation;
        for (axis, angle) in [
            ([1.0, 0.0, 0.0], std::f64::consts::PI), // upside down
            ([0.0, 0.0, 1.0], std::f64::consts::PI), // the other way round on the shank
            ([0.0, 0.0, 1.0], 1.1),
            ([0.3, -0.5, 0.8], 2.4),
            ([0.0, 1.0, 0.0], 0.35),
        ] {
            let m = axis_angle(axis, angle);
            let raw = mounted(&base, &m);
            let r = est(&raw).rotation;
            // segment frame signal of the mounted sensor == that of the reference sensor
            let total = compose(&r, &m);
            let a = angle_between(&total, &reference);
            assert!(a < 1e-3, "axis {axis:?} angle {angle}: off by {a} rad");
        }
    }

    #[test]
    fn standing_only_is_refused_naming_the_missing_walk() {
        let still = vec![[0.0, 0.0, GRAVITY as f32, 0.0, 0.0, 0.0]; 300];
        let e = estimate(still.iter().map(|f| &f[..]), &AlignConfig::default()).unwrap_err();
        assert!(matches!(e, AlignError::NoMotion { found: 0, .. }), "{e}");
        assert!(e.to_string().contains("swing axis"));
        assert_eq!(
            estimate(std::iter::empty(), &AlignConfig::default()),
            Err(AlignError::Empty)
        );
    }

    #[test]
    fn mean_of_rotations() {
        let a = axis_angle([0.0, 0.0, 1.0], 0.2);
        let b = axis_angle([0.0, 0.0, 1.0], -0.2);
        let m = mean_rotation(&[a, b]).unwrap();
        assert!(angle_between(&m, &IDENTITY) < 1e-6);
        assert!(mean_rotation(&[]).is_none());
        let mut row = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        rotate_row(
            &[axis_angle([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2)],
            &mut row,
        );
        let want = [-2.0, 1.0, 3.0, -5.0, 4.0, 6.0];
        for (a, b) in row.iter().zip(want) {
            assert!((a - b).abs() < 1e-5, "{row:?}");
        }
    }
}
