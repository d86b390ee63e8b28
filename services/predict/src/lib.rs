//! The predictor: the paper's network (LSTM + fully connected), its model file, the walking
//! phase and the assist timing derived from the predicted force.
//!
//! * [`align`]: the IMU-to-segment rotation estimated from standing and walking (calibration);
//! * [`model`]: the safetensors model file (PyTorch names, `exo.model` metadata), validated;
//! * [`kernels`]: the SIMD kernels of the predictor (scalar reference, SSE2, AVX2 + FMA, NEON);
//! * [`lstm`]: [`lstm::Predictor`], allocation-free streaming inference over the last n frames;
//! * [`gait`]: [`gait::GaitTracker`], phases and swing-onset / heel-strike events per foot;
//! * [`mounting`]: [`mounting::MountingCheck`], whether each IMU still sits the way the running
//!   model expects (a sensor upside down or reversed holds the assists);
//! * [`session`]: a wearer's session calibration of a model (from a recording or the live
//!   frames);
//! * [`step`]: the per-frame prediction step ([`step::PredictionStep`]) used live and offline,
//!   and the live predictor's frame step ([`step::FrameStep`]).

pub mod align;
pub mod gait;
pub mod kernels;
pub mod lstm;
pub mod model;
pub mod mounting;
pub mod session;
pub mod step;
