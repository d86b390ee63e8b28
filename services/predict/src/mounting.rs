//! The mounting check: does each IMU still sit the way the running model expects?
//!
//! A format-2 model carries one sensor → segment rotation per site ([`crate::align`]): its
//! training wearers' mean mounting, or a wearer's own calibration. The network is only right
//! for inputs in that segment frame. A sensor strapped on upside down, turned round the leg, or
//! slipped on its strap feeds it something else, and its predictions (and the assists timed
//! from them) are then wrong without looking wrong. So the predictor watches, frame by frame,
//! the two things that define the segment frame, in that frame:
//!
//! * **up**: the direction of the specific force averaged over the last second or so (an
//!   exponential mean, τ = [`MountingConfig::gravity_tau_frames`]). Standing it is gravity;
//!   walking, the shank swings about the vertical and its linear accelerations average out, so
//!   the mean stays within a few tens of degrees of it. More than
//!   [`MountingConfig::max_tilt_deg`] from the segment's `+z` → the site is **tilted**;
//! * **forward swing**: the direction of the swing's asymmetry `Σ |ω_h|² ω_h` of the horizontal
//!   angular velocity `ω_h` over the frames with motion (exponentially forgotten over
//!   [`MountingConfig::swing_memory_frames`] of them), the statistic
//!   [`crate::align::estimate`] decides the axis sign with (horizontal only: the yaw of a turn
//!   would otherwise weight a turn's side steps up). Once it is decided (at least
//!   [`MountingConfig::min_swing_frames`] motion frames, and `|Σ |ω_h|² ω_h|` at least
//!   [`MountingConfig::sign_margin`] of `Σ |ω_h|³`), its direction more than
//!   [`MountingConfig::max_heading_deg`] from `+x` for [`MountingConfig::reversed_frames`]
//!   frames in a row → the site is **reversed** (a sensor strapped on back to front reads the
//!   swing backwards: 180°; turned a quarter round the leg: 90°; a pivot turn can swing it past
//!   the limit for a few tenths of a second, hence the run). An undecided asymmetry (standing;
//!   a foot IMU, whose swing is nearly symmetric) says nothing and blocks nothing: a sensor
//!   strapped on back to front is only found once the wearer has walked a few steps
//!   ([`MountingConfig::require_swing`] is the stricter rule: trusted only once the swing has
//!   shown the sensor the right way round). That grace is for the start of a session only: a
//!   check that joins one already running (a predictor restarted, swapped in or started as a
//!   new standby: [`MountingConfig::joined_frames`], [`MountingCheck::join_running_session`])
//!   or that starts while the wearer walks ([`MountingConfig::moving_start_frames`]) has not
//!   seen the strides that may have told already, and waits for its own. The live predictor
//!   reads the last [`exo_shared::topics::FRAME_HISTORY`] frames the bus keeps, so mid-walk
//!   those strides are often in them and it is decided before its first prediction. A site
//!   whose swing sign the model does not know
//!   (`align.swing_known` of the model file: the calibration's swing could not decide it) is
//!   checked for up only.
//!
//! The verdict is [`Mounting::Settling`] until the mean of up has seen
//! [`MountingConfig::settle_frames`] frames since the start.
//! Anything but [`Mounting::Ok`] makes the live predictor mark its prediction
//! [`exo_shared::payload::flags::UNTRUSTED`], and the actuator never assists on such a
//! prediction: the check fails toward "no assist". A model without an IMU calibration (format 1,
//! raw sensor axes) has no expected mounting: the check always answers [`Mounting::Ok`].
//!
//! Allocation-free; a few dozen multiplications per site and frame.

use crate::align::Rotation;
use exo_shared::payload::{IMU_CHANNELS, MAX_IMUS};

/// Settings of the mounting check (the fields of `exo-predict --mounting FILE`, TOML). The
/// defaults are chosen from what a mounting error looks like (an upside-down or reversed sensor
/// is 180° off, a quarter turn 90°; a normal strapping is within ±20° of the mean) with room for
/// the shank's own lean, not fitted to any dataset.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MountingConfig {
    /// `false`: nothing is checked, every prediction is trusted (as for a model without an IMU
    /// calibration).
    pub enabled: bool,
    /// Time constant of the mean specific force, frames.
    pub gravity_tau_frames: f32,
    /// Frames of that mean before the first verdict.
    pub settle_frames: u32,
    /// The mean specific force may lean this far from the segment's up, degrees.
    pub max_tilt_deg: f32,
    /// Below this share of g the mean specific force has no direction (falling, a sensor
    /// spinning): the site is [`Mounting::Tilted`].
    pub min_gravity_share: f32,
    /// A frame is in motion when `|ω| >` this, rad/s (as [`crate::align::AlignConfig`]).
    pub motion_gyr: f32,
    /// Memory of the swing asymmetry, motion frames.
    pub swing_memory_frames: f32,
    /// Fewest motion frames before the swing asymmetry is judged.
    pub min_swing_frames: u32,
    /// The asymmetry decides the forward direction when `|Σ |ω|² ω| >=` this share of
    /// `Σ |ω|³` (as [`crate::align::AlignConfig::sign_margin`]).
    pub sign_margin: f32,
    /// The forward swing may turn this far from the segment's `+x` about the vertical, degrees …
    pub max_heading_deg: f32,
    /// … except for fewer than this many frames in a row.
    pub reversed_frames: u32,
    /// The stricter rule: a site whose swing sign the model knows is trusted only once its
    /// swing has shown it the right way round ([`Mounting::Unconfirmed`] until then). No
    /// assist on a sensor strapped back to front, at the cost of the first strides after every
    /// start of the predictor. Off by default.
    pub require_swing: bool,
    /// A check that starts while the wearer walks: a site with at least this many motion
    /// frames among its first [`MountingConfig::settle_frames`] is trusted only once its swing
    /// has shown it the right way round, as with [`MountingConfig::require_swing`]. A start
    /// while standing (a session's start) needs no such proof, so its first steps are
    /// assisted; a start in the middle of a walk knows nothing of the strides before it (they
    /// are what would have found a sensor strapped back to front) and waits for its own. `0`:
    /// off. At most `settle_frames`.
    pub moving_start_frames: u32,
    /// A live predictor that receives at least this many frames from before its start (the
    /// bus's history: it joined a session already running — a restart after a crash, a live
    /// swap, a new hot standby) trusts a site only once its swing has shown it the right way
    /// round ([`MountingCheck::join_running_session`]), whatever the wearer did when it
    /// started: the predictor before it may have found the sensor reversed, and that finding
    /// died with it. `0`: off.
    pub joined_frames: u32,
}

impl Default for MountingConfig {
    fn default() -> Self {
        let align = crate::align::AlignConfig::default();
        Self {
            enabled: true,
            gravity_tau_frames: 100.0,
            settle_frames: 100,
            max_tilt_deg: 45.0,
            min_gravity_share: 0.5,
            motion_gyr: align.motion_gyr as f32,
            swing_memory_frames: 300.0,
            min_swing_frames: 50,
            sign_margin: align.sign_margin as f32,
            max_heading_deg: 60.0,
            reversed_frames: 30,
            require_swing: false,
            moving_start_frames: 10,
            joined_frames: 100,
        }
    }
}

/// A setting of [`MountingConfig`] out of its range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("mounting.{field} = {value}: expected {expected}")]
pub struct MountingConfigError {
    pub field: &'static str,
    pub value: f64,
    pub expected: &'static str,
}

impl MountingConfig {
    /// Checks every field, naming the first one out of range.
    pub fn validate(&self) -> Result<(), MountingConfigError> {
        type Rule = (&'static str, f64, fn(f64) -> bool, &'static str);
        let frames = |v: f64| v >= 1.0;
        let angle = |v: f64| v > 0.0 && v <= 180.0;
        let rules: [Rule; 9] = [
            (
                "gravity_tau_frames",
                self.gravity_tau_frames as f64,
                frames,
                ">= 1 frame",
            ),
            (
                "settle_frames",
                self.settle_frames as f64,
                frames,
                ">= 1 frame",
            ),
            (
                "max_tilt_deg",
                self.max_tilt_deg as f64,
                angle,
                "in (0, 180] degrees",
            ),
            (
                "min_gravity_share",
                self.min_gravity_share as f64,
                |v| (0.0..1.0).contains(&v),
                "in [0, 1)",
            ),
            (
                "motion_gyr",
                self.motion_gyr as f64,
                |v| v > 0.0,
                "> 0 rad/s",
            ),
            (
                "swing_memory_frames",
                self.swing_memory_frames as f64,
                frames,
                ">= 1 frame",
            ),
            (
                "min_swing_frames",
                self.min_swing_frames as f64,
                frames,
                ">= 1 frame",
            ),
            (
                "sign_margin",
                self.sign_margin as f64,
                |v| v > 0.0 && v <= 1.0,
                "in (0, 1]",
            ),
            (
                "max_heading_deg",
                self.max_heading_deg as f64,
                angle,
                "in (0, 180] degrees",
            ),
        ];
        for (field, value, ok, expected) in rules {
            if !(value.is_finite() && ok(value)) {
                return Err(MountingConfigError {
                    field,
                    value,
                    expected,
                });
            }
        }
        if self.moving_start_frames > self.settle_frames {
            return Err(MountingConfigError {
                field: "moving_start_frames",
                value: self.moving_start_frames as f64,
                expected: "0 (off) up to settle_frames (it counts motion within them)",
            });
        }
        Ok(())
    }
}

/// The verdict on one site, or on all of them (the worst).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mounting {
    /// As the model expects (or no expectation: a format-1 model).
    Ok,
    /// Not enough frames yet to tell.
    Settling,
    /// Up is this many degrees from the segment's `+z`.
    Tilted { deg: f32 },
    /// The forward swing is this many degrees from the segment's `+x` about the vertical.
    Reversed { deg: f32 },
    /// The swing has not yet shown the sensor the right way round, and it must
    /// ([`MountingConfig::require_swing`], or a start while walking:
    /// [`MountingConfig::moving_start_frames`], a check that joined a running session:
    /// [`MountingConfig::joined_frames`]).
    Unconfirmed,
}

impl Mounting {
    /// Whether a prediction from these inputs may cause an assist.
    pub fn trusted(&self) -> bool {
        matches!(self, Mounting::Ok)
    }
}

impl std::fmt::Display for Mounting {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Mounting::Ok => write!(f, "as the model expects"),
            Mounting::Settling => write!(f, "settling"),
            Mounting::Tilted { deg } => write!(
                f,
                "tilted: its up is {deg:.0}° from the model's (upside down or slipped?)"
            ),
            Mounting::Reversed { deg } => write!(
                f,
                "reversed: its forward swing is {deg:.0}° from the model's (strapped on the \
                 other way round?)"
            ),
            Mounting::Unconfirmed => write!(
                f,
                "not yet confirmed by the swing (joined a running session, started while \
                 walking, or require_swing): a few steps show it"
            ),
        }
    }
}

#[derive(Debug, Clone, Copy)]
struct Site {
    rotation: Rotation,
    up: [f32; 3],
    frames: u32,
    skew: [f32; 2],
    cube: f32,
    motion: u32,
    /// Frames in a row with the swing decided beyond the heading limit.
    beyond: u32,
    /// Whether the swing is judged (the model knows its sign).
    judge_swing: bool,
    /// The swing has been decided within the heading limit at least once.
    confirmed: bool,
    /// The swing must confirm this site before it is trusted: it started while walking
    /// ([`MountingConfig::moving_start_frames`]) or joined a running session.
    must_confirm: bool,
}

impl Site {
    fn new(rotation: Rotation, judge_swing: bool) -> Self {
        Self {
            rotation,
            judge_swing,
            confirmed: false,
            must_confirm: false,
            up: [0.0; 3],
            frames: 0,
            skew: [0.0; 2],
            cube: 0.0,
            motion: 0,
            beyond: 0,
        }
    }

    fn update(&mut self, ch: &[f32], cfg: &MountingConfig) {
        let r = &self.rotation;
        let rot = |v: [f32; 3]| -> [f32; 3] {
            std::array::from_fn(|i| r[i][0] * v[0] + r[i][1] * v[1] + r[i][2] * v[2])
        };
        let a = rot([ch[0], ch[1], ch[2]]);
        let w = rot([ch[3], ch[4], ch[5]]);
        // the mean starts as a plain average and becomes exponential after τ frames, so the
        // first verdict does not lean towards the zero it started from
        self.frames = self.frames.saturating_add(1);
        let k = (1.0 / self.frames as f32).max(1.0 / cfg.gravity_tau_frames);
        for (u, a) in self.up.iter_mut().zip(a) {
            *u += k * (a - *u);
        }
        let wn = (w[0] * w[0] + w[1] * w[1] + w[2] * w[2]).sqrt();
        if wn > cfg.motion_gyr {
            self.motion = self.motion.saturating_add(1);
            let keep = 1.0 - 1.0 / cfg.swing_memory_frames;
            let h2 = w[0] * w[0] + w[1] * w[1];
            for (s, w) in self.skew.iter_mut().zip(w) {
                *s = keep * *s + h2 * w;
            }
            self.cube = keep * self.cube + h2 * h2.sqrt();
            if cfg.moving_start_frames > 0
                && self.frames <= cfg.settle_frames
                && self.motion >= cfg.moving_start_frames
            {
                self.must_confirm = true;
            }
        }
        self.beyond = match self.heading(cfg) {
            Some(deg) if !at_most(deg, cfg.max_heading_deg) => self.beyond.saturating_add(1),
            Some(_) => {
                self.confirmed = true;
                0
            }
            None => 0,
        };
    }

    /// The decided forward swing's angle from `+x` about the vertical, degrees.
    fn heading(&self, cfg: &MountingConfig) -> Option<f32> {
        let [sx, sy] = self.skew;
        let decided = self.judge_swing
            && self.motion >= cfg.min_swing_frames
            && self.cube > 0.0
            && (sx * sx + sy * sy).sqrt() >= cfg.sign_margin * self.cube;
        decided.then(|| sy.atan2(sx).abs().to_degrees())
    }

    fn verdict(&self, cfg: &MountingConfig) -> Mounting {
        if self.frames < cfg.settle_frames {
            return Mounting::Settling;
        }
        let [x, y, z] = self.up;
        let norm = (x * x + y * y + z * z).sqrt();
        let tilt = (z / norm.max(f32::MIN_POSITIVE))
            .clamp(-1.0, 1.0)
            .acos()
            .to_degrees();
        if !at_most(cfg.min_gravity_share * crate::align::GRAVITY as f32, norm)
            || !at_most(tilt, cfg.max_tilt_deg)
        {
            return Mounting::Tilted { deg: tilt };
        }
        match self.heading(cfg) {
            Some(deg) if self.beyond >= cfg.reversed_frames => Mounting::Reversed { deg },
            _ if (cfg.require_swing || self.must_confirm)
                && self.judge_swing
                && !self.confirmed =>
            {
                Mounting::Unconfirmed
            }
            _ => Mounting::Ok,
        }
    }
}

/// `v <= limit`, false for NaN (a sensor reading NaN is not trusted).
fn at_most(v: f32, limit: f32) -> bool {
    v <= limit
}

/// The mounting check of one model's IMU sites: see the module docs.
#[derive(Debug, Clone)]
pub struct MountingCheck {
    cfg: MountingConfig,
    sites: [Option<Site>; MAX_IMUS],
    n: usize,
    verdict: Mounting,
}

impl MountingCheck {
    /// The check of `model`'s sites against its IMU calibration (none for a format-1 model).
    pub fn of_model(model: &crate::model::Model, cfg: MountingConfig) -> Self {
        let align = model.file_meta().align.as_ref();
        Self::new(
            align.map(|a| a.rotations.as_slice()),
            align.and_then(|a| a.swing_known.as_deref()),
            cfg,
        )
    }

    /// The check of sites mounted as `rotations` says (one per site, input order); `None`: the
    /// model has no IMU calibration and nothing is checked. `swing_known`: per site, whether
    /// the forward swing is judged too (`None`: every site).
    pub fn new(
        rotations: Option<&[Rotation]>,
        swing_known: Option<&[bool]>,
        cfg: MountingConfig,
    ) -> Self {
        let mut sites = [None; MAX_IMUS];
        let mut n = 0;
        if let Some(rs) = rotations.filter(|_| cfg.enabled) {
            for (k, (s, r)) in sites.iter_mut().zip(rs).enumerate() {
                let judge = swing_known.is_none_or(|j| j.get(k).copied().unwrap_or(false));
                *s = Some(Site::new(*r, judge));
                n += 1;
            }
        }
        Self {
            cfg,
            sites,
            n,
            verdict: if n == 0 {
                Mounting::Ok
            } else {
                Mounting::Settling
            },
        }
    }

    /// The settings.
    pub fn config(&self) -> &MountingConfig {
        &self.cfg
    }

    /// Whether anything is checked (the model has an IMU calibration).
    pub fn active(&self) -> bool {
        self.n > 0
    }

    /// Takes one frame's input row (`6 × sites` channels, sensor axes, m/s² and rad/s) and
    /// returns the verdict on all sites: the first site not [`Mounting::Ok`], else `Ok`.
    pub fn update(&mut self, row: &[f32]) -> Mounting {
        if self.n == 0 {
            return Mounting::Ok;
        }
        let mut verdict = Mounting::Ok;
        for (site, ch) in self.sites[..self.n]
            .iter_mut()
            .flatten()
            .zip(row.chunks_exact(IMU_CHANNELS))
        {
            site.update(ch, &self.cfg);
            if verdict == Mounting::Ok {
                verdict = site.verdict(&self.cfg);
            }
        }
        self.verdict = verdict;
        verdict
    }

    /// Whether the check runs and the swing has shown every site whose swing sign the model
    /// knows the right way round at least once (a site checked for gravity only has nothing
    /// to confirm): the trust of an [`Mounting::Ok`] verdict is then proven, not only the
    /// start-of-session grace. False when nothing is checked (a model without IMU
    /// calibration: nothing is proven).
    pub fn confirmed(&self) -> bool {
        self.n > 0
            && self.sites[..self.n]
                .iter()
                .flatten()
                .all(|s| s.confirmed || !s.judge_swing)
    }

    /// The verdict on `site` after the last frame.
    pub fn site(&self, site: usize) -> Option<Mounting> {
        self.sites.get(site)?.as_ref().map(|s| s.verdict(&self.cfg))
    }

    /// The verdict after the last frame.
    pub fn verdict(&self) -> Mounting {
        self.verdict
    }

    /// This check joined a session already running (the live predictor's history frames):
    /// from now on every site whose swing sign the model knows is trusted only once its swing
    /// has shown it the right way round ([`MountingConfig::joined_frames`]).
    pub fn join_running_session(&mut self) {
        for s in self.sites.iter_mut().flatten() {
            s.must_confirm = true;
        }
    }

    /// Forgets what was seen (the sensors were strapped on again).
    pub fn reset(&mut self) {
        for s in self.sites.iter_mut().flatten() {
            *s = Site::new(s.rotation, s.judge_swing);
        }
        if self.n > 0 {
            self.verdict = Mounting::Settling;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::align::{IDENTITY, axis_angle, testing::walk};

    /// `frames` (segment frame) as a sensor mounted with `segment → sensor` rotation `m` reads
    /// them.
    fn as_mounted(frames: &[[f32; 6]], m: &Rotation) -> Vec<[f32; 6]> {
        frames
            .iter()
            .map(|f| {
                let mut s = *f;
                crate::align::rotate_site(m, &mut s);
                s
            })
            .collect()
    }

    fn run(check: &mut MountingCheck, frames: &[[f32; 6]]) -> Vec<Mounting> {
        frames.iter().map(|f| check.update(f)).collect()
    }

    fn check() -> MountingCheck {
        MountingCheck::new(Some(&[IDENTITY]), None, MountingConfig::default())
    }

    #[test]
    fn a_sensor_mounted_as_the_model_expects_passes_after_settling() {
        let v = run(&mut check(), &walk(1500));
        assert!(v[..99].iter().all(|m| *m == Mounting::Settling));
        assert!(v[99..].iter().all(Mounting::trusted), "{:?}", v.last());
    }

    #[test]
    fn a_normal_strapping_error_of_25_degrees_passes() {
        for axis in [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]] {
            let m = axis_angle(axis, 25f64.to_radians());
            let v = run(&mut check(), &as_mounted(&walk(1500), &m));
            assert!(
                v[99..].iter().all(Mounting::trusted),
                "{axis:?}: {:?}",
                v.last()
            );
        }
    }

    #[test]
    fn a_sensor_upside_down_is_tilted_from_its_first_verdict() {
        // upside down: rotated 180° about the swing axis (up and forward both turn)
        let m = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let v = run(&mut check(), &as_mounted(&walk(1500), &m));
        assert!(
            v[99..]
                .iter()
                .all(|m| matches!(m, Mounting::Tilted { deg } if *deg > 150.0)),
            "{:?}",
            &v[99..110]
        );
    }

    #[test]
    fn a_sensor_strapped_back_to_front_is_reversed_once_the_swing_tells() {
        // turned 180° about the vertical: gravity agrees, the swing reads backwards
        let m = axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI);
        let v = run(&mut check(), &as_mounted(&walk(1500), &m));
        // standing (the first 2 s of `walk`): nothing tells yet
        assert!(v[100..200].iter().all(Mounting::trusted));
        // within the first strides of walking it is reversed, and it stays so
        let first = v
            .iter()
            .position(|m| matches!(m, Mounting::Reversed { .. }));
        let first = first.expect("the reversed swing was never found");
        assert!(first < 200 + 150, "found only at frame {first}");
        assert!(
            v[first..]
                .iter()
                .all(|m| matches!(m, Mounting::Reversed { deg } if *deg > 170.0))
        );
    }

    #[test]
    fn a_site_whose_swing_sign_the_model_does_not_know_is_checked_for_gravity_only() {
        let back = axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI);
        let upside = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let cfg = MountingConfig::default();
        let mut c = MountingCheck::new(Some(&[IDENTITY]), Some(&[false]), cfg);
        assert!(
            run(&mut c, &as_mounted(&walk(1500), &back))[99..]
                .iter()
                .all(Mounting::trusted)
        );
        let mut c = MountingCheck::new(Some(&[IDENTITY]), Some(&[false]), cfg);
        let v = run(&mut c, &as_mounted(&walk(1500), &upside));
        assert!(matches!(v.last(), Some(Mounting::Tilted { .. })));
    }

    #[test]
    fn with_require_swing_a_sensor_is_trusted_only_once_its_swing_showed_it_the_right_way_round() {
        let cfg = MountingConfig {
            require_swing: true,
            ..Default::default()
        };
        // right way round: held while standing (the first 2 s of `walk`), trusted within the
        // first stride, and it stays trusted through a pause (confirmation is not forgotten)
        let mut c = MountingCheck::new(Some(&[IDENTITY]), None, cfg);
        let v = run(&mut c, &walk(1500));
        assert!(v[100..200].iter().all(|m| *m == Mounting::Unconfirmed));
        let first = v
            .iter()
            .position(Mounting::trusted)
            .expect("never confirmed");
        assert!((200..350).contains(&first), "confirmed at frame {first}");
        assert!(v[first..].iter().all(Mounting::trusted));
        let standing = vec![walk(10)[0]; 300];
        assert!(run(&mut c, &standing).iter().all(Mounting::trusted));
        // back to front: never trusted, not even in the first stride
        let back = axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI);
        let mut c = MountingCheck::new(Some(&[IDENTITY]), None, cfg);
        let v = run(&mut c, &as_mounted(&walk(1500), &back));
        assert!(v.iter().all(|m| !m.trusted()));
        // a site whose swing sign the model does not know is not waited for
        let mut c = MountingCheck::new(Some(&[IDENTITY]), Some(&[false]), cfg);
        assert!(run(&mut c, &walk(300))[100..].iter().all(Mounting::trusted));
    }

    /// A check that starts in the middle of a walk (`walk` from its 3rd second: in motion from
    /// the first frame), as a predictor restarted or swapped in mid-walk without history.
    fn mid_walk(frames: usize) -> Vec<[f32; 6]> {
        walk(frames + 300)[300..].to_vec()
    }

    #[test]
    fn a_restarted_predictor_mid_walk_gave_a_back_to_front_sensor_its_first_strides_again() {
        let back = axis_angle([0.0, 0.0, 1.0], std::f64::consts::PI);
        let frames = as_mounted(&mid_walk(1500), &back);
        // the default: a start while walking waits for the swing, which shows the sensor
        // backwards: never trusted, not for one frame
        let v = run(&mut check(), &frames);
        assert!(v.iter().all(|m| !m.trusted()), "trusted at {:?}", {
            v.iter().position(Mounting::trusted)
        });
        assert!(matches!(v.last(), Some(Mounting::Reversed { .. })));
        // the bug: with the rule off, the frames between settling and the swing's verdict
        // are trusted (the strides that had told the predictor before its restart are lost)
        let off = MountingConfig {
            moving_start_frames: 0,
            ..Default::default()
        };
        let mut c = MountingCheck::new(Some(&[IDENTITY]), None, off);
        let trusted = run(&mut c, &frames).iter().filter(|m| m.trusted()).count();
        assert!(trusted > 0, "the rule-off run never trusted the sensor");
    }

    #[test]
    fn a_check_started_while_walking_trusts_a_sensor_the_right_way_round_once_its_swing_shows_it() {
        let v = run(&mut check(), &mid_walk(1500));
        assert!(v[..99].iter().all(|m| *m == Mounting::Settling));
        let first = v
            .iter()
            .position(Mounting::trusted)
            .expect("never confirmed");
        // 50 motion frames of a 1 Hz gait whose swing is 40 % of it: the second stride
        assert!((99..250).contains(&first), "confirmed at frame {first}");
        assert!(v[first..].iter().all(Mounting::trusted));
        // a start while standing is trusted by grace, not confirmed, until the swing shows it
        let mut c = check();
        run(&mut c, &walk(150));
        assert!(c.verdict().trusted() && !c.confirmed());
        run(&mut c, &walk(600)[150..]);
        assert!(c.confirmed());
        assert!(!MountingCheck::new(None, None, Default::default()).confirmed());
        // a start while standing is trusted once settled, before any step (the session's start
        // keeps its first assists)
        let v = run(&mut check(), &walk(300));
        assert!(v[99..200].iter().all(Mounting::trusted));
        // a site whose swing sign the model does not know is not waited for
        let mut c = MountingCheck::new(Some(&[IDENTITY]), Some(&[false]), Default::default());
        assert!(
            run(&mut c, &mid_walk(300))[99..]
                .iter()
                .all(Mounting::trusted)
        );
    }

    #[test]
    fn a_quarter_turn_round_the_leg_is_reversed() {
        let m = axis_angle([0.0, 0.0, 1.0], std::f64::consts::FRAC_PI_2);
        let v = run(&mut check(), &as_mounted(&walk(1500), &m));
        assert!(matches!(v.last(), Some(Mounting::Reversed { deg }) if *deg > 80.0));
    }

    #[test]
    fn a_calibration_that_matches_the_mounting_makes_it_pass() {
        // the same upside-down sensor, with the model calibrated to it (rotation = mᵀ)
        let m = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let back = axis_angle([0.0, 1.0, 0.0], -std::f64::consts::PI);
        let mut c = MountingCheck::new(Some(&[back]), None, MountingConfig::default());
        let v = run(&mut c, &as_mounted(&walk(1500), &m));
        assert!(v[99..].iter().all(Mounting::trusted), "{:?}", v.last());
    }

    #[test]
    fn every_site_is_checked_and_the_first_bad_one_is_reported() {
        let up_down = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let good = walk(600);
        let bad = as_mounted(&good, &up_down);
        let mut c =
            MountingCheck::new(Some(&[IDENTITY, IDENTITY]), None, MountingConfig::default());
        let mut last = Mounting::Settling;
        for (g, b) in good.iter().zip(&bad) {
            let mut row = [0f32; 12];
            row[..6].copy_from_slice(g);
            row[6..].copy_from_slice(b);
            last = c.update(&row);
        }
        assert!(matches!(last, Mounting::Tilted { .. }), "{last:?}");
        assert_eq!(c.site(0), Some(Mounting::Ok));
        assert!(matches!(c.site(1), Some(Mounting::Tilted { .. })));
    }

    #[test]
    fn a_sensor_turned_over_mid_run_is_caught_within_two_seconds_and_reset_starts_over() {
        let good = walk(1000);
        let m = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let mut c = check();
        run(&mut c, &good);
        assert!(c.verdict().trusted());
        let v = run(&mut c, &as_mounted(&good, &m));
        let caught = v.iter().position(|m| !m.trusted()).expect("never caught");
        assert!(caught < 200, "caught after {caught} frames");
        c.reset();
        assert_eq!(c.verdict(), Mounting::Settling);
        assert_eq!(c.update(&good[0]), Mounting::Settling);
    }

    #[test]
    fn a_model_without_calibration_checks_nothing() {
        let mut c = MountingCheck::new(None, None, MountingConfig::default());
        assert!(!c.active());
        let m = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        let v = run(&mut c, &as_mounted(&walk(300), &m));
        assert!(v.iter().all(Mounting::trusted));
    }

    #[test]
    fn the_check_can_be_turned_off_and_settings_out_of_range_are_named() {
        let cfg = MountingConfig {
            enabled: false,
            ..Default::default()
        };
        let mut c = MountingCheck::new(Some(&[IDENTITY]), None, cfg);
        let m = axis_angle([0.0, 1.0, 0.0], std::f64::consts::PI);
        assert!(!c.active());
        assert!(
            run(&mut c, &as_mounted(&walk(300), &m))
                .iter()
                .all(Mounting::trusted)
        );
        assert_eq!(MountingConfig::default().validate(), Ok(()));
        let bad: MountingConfig = toml::from_str("max_tilt_deg = 200.0").unwrap();
        let e = bad.validate().unwrap_err().to_string();
        assert_eq!(
            e,
            "mounting.max_tilt_deg = 200: expected in (0, 180] degrees"
        );
        let bad: MountingConfig = toml::from_str("moving_start_frames = 150").unwrap();
        assert_eq!(
            bad.validate().unwrap_err().to_string(),
            "mounting.moving_start_frames = 150: expected 0 (off) up to settle_frames (it counts \
             motion within them)"
        );
        let e = toml::from_str::<MountingConfig>("max_tilt = 30.0").unwrap_err();
        assert!(e.to_string().contains("unknown field `max_tilt`"), "{e}");
    }

    #[test]
    fn a_falling_or_zero_reading_sensor_is_not_trusted() {
        let v = run(&mut check(), &vec![[0.0; 6]; 200]);
        assert!(
            matches!(v.last(), Some(Mounting::Tilted { .. })),
            "{:?}",
            v.last()
        );
    }
}
