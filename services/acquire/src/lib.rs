//! Sensor acquisition: sources of raw IMU and insole samples.
//!
//! * [`sim`]: the built-in simulated subject (gait model, sensors, radio);
//! * replay of a dataset or a raw recording;
//! * hardware drivers (their own issue).

pub mod sim;
