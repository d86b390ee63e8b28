//! The predictor: the paper's network (LSTM + fully connected), its model file, the walking
//! phase and the assist timing derived from the predicted force.

pub mod gait;
pub mod lstm;
pub mod model;
