//! The numbers the paper reports for its experiments (nine subjects, Loadsol insoles, TSND151
//! IMUs), to print next to ours. Only what the text states is here: the figures themselves are
//! not available, so the n- and s-curves are known by their end points only.

use serde::Serialize;

/// Experiment 1, overall mean absolute error, N.
pub const MAE_OVERALL_N: f64 = 33.9;
/// Experiment 1, the range of the per-subject mean absolute errors, N.
pub const MAE_SUBJECT_RANGE_N: (f64, f64) = (23.5, 48.8);
/// "about 7.5 % of the average body weight" (the per-subject maximum).
pub const MAE_SUBJECT_MAX_PCT_BW: f64 = 7.5;
/// Mean body mass of the paper's subjects, kg (72.7 ± 11.3).
pub const BODY_MASS_KG: f64 = 72.7;
/// Timing difference while walking: the average and the largest per-subject average, s.
pub const TIMING_WALKING_S: f64 = 0.055;
pub const TIMING_WALKING_MAX_S: f64 = 0.079;
/// Timing difference at the start of walking: the average and the largest per-subject one, s.
pub const TIMING_START_S: f64 = 0.093;
pub const TIMING_START_MAX_S: f64 = 0.175;
/// The n-curve (s = 20): error at n = 1 and at n = 100, % of body weight.
pub const N_CURVE_PCT_BW: (f64, f64) = (6.7, 4.2);
/// The s-curve (n = 20): error at s = 1 and at s = 500, % of body weight.
pub const S_CURVE_PCT_BW: (f64, f64) = (4.6, 12.6);
/// The values of n and s the paper tested.
pub const N_VALUES: [usize; 6] = [1, 5, 10, 20, 50, 100];
pub const S_VALUES: [usize; 8] = [1, 10, 20, 50, 100, 150, 200, 500];
/// Experiment 2 (wearing the exoskeleton): overall MAE, per-subject range, N; timing
/// predicted versus measured while walking and at the start, s.
pub const EXP2_MAE_OVERALL_N: f64 = 40.3;
pub const EXP2_MAE_SUBJECT_RANGE_N: (f64, f64) = (27.3, 62.0);
pub const EXP2_TIMING_WALKING_S: f64 = 0.05;
pub const EXP2_TIMING_START_S: f64 = 0.08;

/// All of the above, for `metrics.json`.
#[derive(Debug, Clone, Serialize)]
pub struct PaperNumbers {
    pub mae_overall_n: f64,
    pub mae_subject_range_n: (f64, f64),
    pub mae_subject_max_pct_bw: f64,
    pub timing_walking_s: f64,
    pub timing_walking_max_subject_s: f64,
    pub timing_start_s: f64,
    pub timing_start_max_subject_s: f64,
    pub n_curve_pct_bw_first_last: (f64, f64),
    pub s_curve_pct_bw_first_last: (f64, f64),
    pub exp2_mae_overall_n: f64,
    pub exp2_mae_subject_range_n: (f64, f64),
    pub exp2_timing_walking_s: f64,
    pub exp2_timing_start_s: f64,
}

pub fn numbers() -> PaperNumbers {
    PaperNumbers {
        mae_overall_n: MAE_OVERALL_N,
        mae_subject_range_n: MAE_SUBJECT_RANGE_N,
        mae_subject_max_pct_bw: MAE_SUBJECT_MAX_PCT_BW,
        timing_walking_s: TIMING_WALKING_S,
        timing_walking_max_subject_s: TIMING_WALKING_MAX_S,
        timing_start_s: TIMING_START_S,
        timing_start_max_subject_s: TIMING_START_MAX_S,
        n_curve_pct_bw_first_last: N_CURVE_PCT_BW,
        s_curve_pct_bw_first_last: S_CURVE_PCT_BW,
        exp2_mae_overall_n: EXP2_MAE_OVERALL_N,
        exp2_mae_subject_range_n: EXP2_MAE_SUBJECT_RANGE_N,
        exp2_timing_walking_s: EXP2_TIMING_WALKING_S,
        exp2_timing_start_s: EXP2_TIMING_START_S,
    }
}
