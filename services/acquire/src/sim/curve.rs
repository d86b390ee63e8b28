//! Piecewise cubic Hermite curves: the smooth channels of the gait model.
//!
//! Knots are pushed in non-decreasing time. Two knots at the same time make a corner (the slope
//! may change there, the value should not): for `t` at or after the repeated time the later knot
//! starts the piece. Before the first knot and after the last the curve holds its end value.

#[derive(Debug, Clone, Default)]
pub(crate) struct Curve {
    t: Vec<f64>,
    y: Vec<f64>,
    m: Vec<f64>,
}

impl Curve {
    /// Appends a knot: value `y` and slope `m` (per second) at time `t`. A time before the
    /// previous knot is moved up to it (keeps the curve valid if random variation ever crosses
    /// two events).
    pub(crate) fn push(&mut self, t: f64, y: f64, m: f64) {
        let t = match self.t.last() {
            Some(&last) if t < last => last,
            _ => t,
        };
        self.t.push(t);
        self.y.push(y);
        self.m.push(m);
    }

    /// Value, first and second derivative at `t`.
    pub(crate) fn eval(&self, t: f64) -> (f64, f64, f64) {
        let n = self.t.len();
        if n == 0 {
            return (0.0, 0.0, 0.0);
        }
        if t < self.t[0] {
            return (self.y[0], 0.0, 0.0);
        }
        // last knot with t_i <= t
        let i = self.t.partition_point(|&x| x <= t) - 1;
        if i + 1 >= n {
            return (self.y[n - 1], 0.0, 0.0);
        }
        let h = self.t[i + 1] - self.t[i];
        let s = (t - self.t[i]) / h;
        let (y0, y1) = (self.y[i], self.y[i + 1]);
        let (m0, m1) = (self.m[i] * h, self.m[i + 1] * h);
        let s2 = s * s;
        let s3 = s2 * s;
        let v = (2.0 * s3 - 3.0 * s2 + 1.0) * y0
            + (s3 - 2.0 * s2 + s) * m0
            + (-2.0 * s3 + 3.0 * s2) * y1
            + (s3 - s2) * m1;
        let d1 = (6.0 * s2 - 6.0 * s) * y0
            + (3.0 * s2 - 4.0 * s + 1.0) * m0
            + (-6.0 * s2 + 6.0 * s) * y1
            + (3.0 * s2 - 2.0 * s) * m1;
        let d2 = (12.0 * s - 6.0) * y0
            + (6.0 * s - 4.0) * m0
            + (-12.0 * s + 6.0) * y1
            + (6.0 * s - 2.0) * m1;
        (v, d1 / h, d2 / (h * h))
    }

    pub(crate) fn value(&self, t: f64) -> f64 {
        self.eval(t).0
    }
}

/// Quintic from (p0, v0, acc 0) to (p1, v1, acc 0) over `dur` seconds: position, velocity and
/// acceleration at `s` = elapsed / dur in [0, 1].
pub(crate) fn quintic(p0: f64, v0: f64, p1: f64, v1: f64, dur: f64, s: f64) -> (f64, f64, f64) {
    let vv0 = v0 * dur;
    let p = p1 - p0 - vv0;
    let q = (v1 - v0) * dur;
    let c3 = 10.0 * p - 4.0 * q;
    let c4 = 7.0 * q - 15.0 * p;
    let c5 = 6.0 * p - 3.0 * q;
    let s2 = s * s;
    let s3 = s2 * s;
    let pos = p0 + vv0 * s + c3 * s3 + c4 * s3 * s + c5 * s3 * s2;
    let vel = vv0 + 3.0 * c3 * s2 + 4.0 * c4 * s3 + 5.0 * c5 * s3 * s;
    let acc = 6.0 * c3 * s + 12.0 * c4 * s2 + 20.0 * c5 * s3;
    (pos, vel / dur, acc / (dur * dur))
}

/// The bump 64 s³(1−s)³ (peak 1 at s = ½, zero value, slope and curvature at both ends) with its
/// first and second derivative in `s`.
pub(crate) fn bump(s: f64) -> (f64, f64, f64) {
    if !(0.0..=1.0).contains(&s) {
        return (0.0, 0.0, 0.0);
    }
    let s2 = s * s;
    let s3 = s2 * s;
    let s4 = s3 * s;
    let v = s3 - 3.0 * s4 + 3.0 * s4 * s - s3 * s3;
    let d1 = 3.0 * s2 - 12.0 * s3 + 15.0 * s4 - 6.0 * s4 * s;
    let d2 = 6.0 * s - 36.0 * s2 + 60.0 * s3 - 30.0 * s4;
    (64.0 * v, 64.0 * d1, 64.0 * d2)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hermite_matches_knots_and_derivatives() {
        let mut c = Curve::default();
        c.push(0.0, 1.0, 0.0);
        c.push(1.0, 3.0, 2.0);
        c.push(1.0, 3.0, -1.0); // corner
        c.push(3.0, 0.0, 0.0);
        assert_eq!(c.eval(-1.0), (1.0, 0.0, 0.0));
        assert!((c.value(0.0) - 1.0).abs() < 1e-12);
        assert!((c.value(1.0) - 3.0).abs() < 1e-12);
        assert!(
            (c.eval(1.0).1 + 1.0).abs() < 1e-12,
            "corner: the later slope from t on"
        );
        assert!((c.eval(0.999_999_9).1 - 2.0).abs() < 1e-4);
        assert_eq!(c.eval(5.0), (0.0, 0.0, 0.0));
        // numeric derivative check
        let h = 1e-6;
        for &t in &[0.3, 0.7, 1.6, 2.5] {
            let (v, d1, d2) = c.eval(t);
            let (vp, d1p, _) = c.eval(t + h);
            assert!(((vp - v) / h - d1).abs() < 1e-4);
            assert!(((d1p - d1) / h - d2).abs() < 1e-3);
        }
    }

    #[test]
    fn quintic_boundaries() {
        let (p, v, a) = quintic(0.1, 0.3, 1.4, 0.1, 0.4, 0.0);
        assert!((p - 0.1).abs() < 1e-12 && (v - 0.3).abs() < 1e-12 && a.abs() < 1e-12);
        let (p, v, a) = quintic(0.1, 0.3, 1.4, 0.1, 0.4, 1.0);
        assert!((p - 1.4).abs() < 1e-12 && (v - 0.1).abs() < 1e-9 && a.abs() < 1e-9);
        let (b, d1, _) = bump(0.5);
        assert!((b - 1.0).abs() < 1e-12 && d1.abs() < 1e-12);
    }
}
