//! Simulated subject (being written).
