//! The delay chain, hop by hop, from the stamps in the messages.
//!
//! | hop | from → to | paper |
//! |---|---|---|
//! | `measure→receive` | sample measured (`t_trigger_meas_ns`) → host receipt (`frame.t_in_ns`) | t_dm |
//! | `receive→frame` | receipt → frame published | (resampling) |
//! | `frame→prediction` | frame published → prediction published | t_dc |
//! | `compute` | the network alone (`compute_ns`) | t_dc |
//! | `prediction→command` | prediction published → command written (includes the planned wait) | |
//! | `send lateness` | planned send time → command written | |
//! | `command→motor` | command written → board reports the motor started | t_dr |
//! | `sense` | frame time → prediction published (what the horizon must cover before t_dr) | t_dm + t_dc |
//! | `total t_d` | per assist: `sense` + `command→motor` | t_d |

use exo_shared::payload::*;

use crate::stats::{Samples, Summary};

/// The hops, in chain order.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Hop {
    MeasureToReceive,
    ReceiveToFrame,
    FrameToPrediction,
    Compute,
    PredictionToCommand,
    SendLateness,
    CommandToMotor,
    Sense,
    Total,
}

impl Hop {
    pub const ALL: [Hop; 9] = [
        Hop::MeasureToReceive,
        Hop::ReceiveToFrame,
        Hop::FrameToPrediction,
        Hop::Compute,
        Hop::PredictionToCommand,
        Hop::SendLateness,
        Hop::CommandToMotor,
        Hop::Sense,
        Hop::Total,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Hop::MeasureToReceive => "measure→receive (t_dm)",
            Hop::ReceiveToFrame => "receive→frame",
            Hop::FrameToPrediction => "frame→prediction (t_dc)",
            Hop::Compute => "compute",
            Hop::PredictionToCommand => "prediction→command",
            Hop::SendLateness => "send lateness",
            Hop::CommandToMotor => "command→motor (t_dr)",
            Hop::Sense => "sense (t_dm+t_dc)",
            Hop::Total => "total t_d",
        }
    }

    /// Short name for one-line monitors.
    pub fn short(self) -> &'static str {
        match self {
            Hop::MeasureToReceive => "dm",
            Hop::ReceiveToFrame => "frame",
            Hop::FrameToPrediction => "dc",
            Hop::Compute => "nn",
            Hop::PredictionToCommand => "cmd",
            Hop::SendLateness => "late",
            Hop::CommandToMotor => "dr",
            Hop::Sense => "sense",
            Hop::Total => "td",
        }
    }
}

const RING: usize = 1024;

#[derive(Clone, Copy, Default)]
struct FrameSlot {
    index: u64,
    t_pub: u64,
}

#[derive(Clone, Copy, Default)]
struct PredSlot {
    frame_index: u64,
    t_pub: u64,
    t_frame: u64,
}

#[derive(Clone, Copy, Default)]
struct CmdSlot {
    seq: u64,
    t_written: u64,
    sense: u64,
    used: bool,
}

/// Correlates frames, predictions, commands and actuator events.
pub struct Chain {
    frames: Vec<FrameSlot>,
    preds: Vec<PredSlot>,
    cmds: Vec<CmdSlot>,
    hops: Vec<Samples>,
    /// Messages seen per kind: imu, plantar, frames, predictions, commands, events.
    pub counts: Counts,
}

/// Message counts.
#[derive(Debug, Default, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Counts {
    pub imu: u64,
    pub plantar: u64,
    pub frames: u64,
    pub predictions: u64,
    /// Predictions of a swap candidate in shadow (`role::SHADOW`).
    pub shadow_predictions: u64,
    /// Predictions of the hot standby (`role::STANDBY`): the actuator takes one only for a
    /// frame the active predictor missed, which the `ACTED` events show, not this count.
    pub standby_predictions: u64,
    pub commands: u64,
    pub late_commands: u64,
    pub motor_starts: u64,
    pub dropped_assists: u64,
    pub safe_states: u64,
}

impl Default for Chain {
    fn default() -> Self {
        Self::new()
    }
}

impl Chain {
    pub fn new() -> Self {
        Self {
            frames: vec![FrameSlot::default(); RING],
            preds: vec![PredSlot::default(); RING],
            cmds: vec![CmdSlot::default(); 256],
            hops: Hop::ALL.iter().map(|_| Samples::default()).collect(),
            counts: Counts::default(),
        }
    }

    fn hop(&mut self, h: Hop) -> &mut Samples {
        &mut self.hops[h as usize]
    }

    pub fn imu(&mut self, _s: &ImuSample) {
        self.counts.imu += 1;
    }

    pub fn plantar(&mut self, _s: &PlantarSample) {
        self.counts.plantar += 1;
    }

    pub fn frame(&mut self, f: &Frame) {
        self.counts.frames += 1;
        self.frames[f.index as usize % RING] = FrameSlot {
            index: f.index,
            t_pub: f.t_pub_ns,
        };
        if f.trigger_sensor != u32::MAX {
            self.hop(Hop::MeasureToReceive)
                .push_signed(f.t_in_ns as i64 - f.t_trigger_meas_ns as i64);
            self.hop(Hop::ReceiveToFrame)
                .push_signed(f.t_pub_ns as i64 - f.t_in_ns as i64);
        }
    }

    pub fn prediction(&mut self, p: &Prediction) {
        if p.role != role::ACTIVE {
            if p.role == role::STANDBY {
                self.counts.standby_predictions += 1;
            } else {
                self.counts.shadow_predictions += 1;
            }
            return;
        }
        let slot = &mut self.preds[p.frame_index as usize % RING];
        if slot.frame_index == p.frame_index && slot.t_pub != 0 {
            return; // a second predictor's copy of the same frame
        }
        *slot = PredSlot {
            frame_index: p.frame_index,
            t_pub: p.t_pub_ns,
            t_frame: p.t_frame_ns,
        };
        self.counts.predictions += 1;
        self.hop(Hop::Compute).push(p.compute_ns);
        self.hop(Hop::Sense)
            .push_signed(p.t_pub_ns as i64 - p.t_frame_ns as i64);
        let f = self.frames[p.frame_index as usize % RING];
        if f.index == p.frame_index && f.t_pub != 0 {
            self.hop(Hop::FrameToPrediction)
                .push_signed(p.t_pub_ns as i64 - f.t_pub as i64);
        }
    }

    pub fn command(&mut self, c: &AssistCommand) {
        self.counts.commands += 1;
        if c.flags & flags::LATE != 0 {
            self.counts.late_commands += 1;
        }
        self.hop(Hop::SendLateness)
            .push_signed(c.t_written_ns as i64 - c.t_send_planned_ns as i64);
        let p = self.preds[c.frame_index as usize % RING];
        let mut sense = 0;
        if p.frame_index == c.frame_index && p.t_pub != 0 {
            self.hop(Hop::PredictionToCommand)
                .push_signed(c.t_written_ns as i64 - p.t_pub as i64);
            sense = p.t_pub.saturating_sub(p.t_frame);
        }
        self.cmds[c.seq as usize % 256] = CmdSlot {
            seq: c.seq,
            t_written: c.t_written_ns,
            sense,
            used: false,
        };
    }

    pub fn actuator_event(&mut self, e: &ActuatorEvent) {
        match e.kind {
            actuator_event::STARTED => {
                self.counts.motor_starts += 1;
                let c = self.cmds[e.cmd_seq as usize % 256];
                if c.seq == e.cmd_seq && c.t_written != 0 && !c.used {
                    self.cmds[e.cmd_seq as usize % 256].used = true;
                    let t_start = if e.t_board_host_ns != 0 {
                        e.t_board_host_ns
                    } else {
                        e.t_host_ns
                    };
                    let dr = t_start as i64 - c.t_written as i64;
                    self.hop(Hop::CommandToMotor).push_signed(dr);
                    if c.sense != 0 && dr >= 0 {
                        self.hop(Hop::Total).push(c.sense + dr as u64);
                    }
                }
            }
            actuator_event::DROPPED => self.counts.dropped_assists += 1,
            actuator_event::SAFE_STATE => self.counts.safe_states += 1,
            _ => {}
        }
    }

    /// Summary of one hop so far.
    pub fn summary(&self, h: Hop) -> Summary {
        self.hops[h as usize].summary()
    }

    /// Summary of one hop since the last window, and a new window.
    pub fn take_window(&mut self, h: Hop) -> Summary {
        self.hops[h as usize].take_window()
    }

    /// The samples of one hop.
    pub fn samples(&self, h: Hop) -> &Samples {
        &self.hops[h as usize]
    }

    /// The smallest horizon `s` (frames) that covers the p99 of `t_d` with `margin_ns` to spare,
    /// from the measured total, or from the sum of the hop p99s when no assist was timed yet.
    pub fn recommended_horizon(&self, margin_ns: u64) -> Option<u32> {
        let total = self.summary(Hop::Total);
        let td = if total.count > 0 {
            total.p99_ns
        } else {
            let sense = self.summary(Hop::Sense);
            let dr = self.summary(Hop::CommandToMotor);
            if sense.count == 0 {
                return None;
            }
            sense.p99_ns + dr.p99_ns
        };
        Some(((td + margin_ns).div_ceil(FRAME_PERIOD_NS)) as u32)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bytemuck::Zeroable;

    const MS: u64 = 1_000_000;

    #[test]
    fn hops_from_stamps() {
        let mut c = Chain::new();
        let mut f = Frame::zeroed();
        f.index = 7;
        f.t_frame_ns = 70 * MS;
        f.t_trigger_meas_ns = 71 * MS;
        f.t_in_ns = 79 * MS;
        f.t_pub_ns = 80 * MS;
        c.frame(&f);
        let mut p = Prediction::zeroed();
        p.frame_index = 7;
        p.t_frame_ns = 70 * MS;
        p.t_pub_ns = 82 * MS;
        p.compute_ns = MS / 2;
        c.prediction(&p);
        c.prediction(&p); // a duplicate from a second predictor is not counted twice
        let mut cmd = AssistCommand::zeroed();
        cmd.seq = 1;
        cmd.frame_index = 7;
        cmd.t_send_planned_ns = 200 * MS;
        cmd.t_written_ns = 201 * MS;
        c.command(&cmd);
        let mut e = ActuatorEvent::zeroed();
        e.kind = actuator_event::STARTED;
        e.cmd_seq = 1;
        e.t_board_host_ns = 281 * MS;
        c.actuator_event(&e);
        assert_eq!(c.counts.predictions, 1);
        assert_eq!(c.summary(Hop::MeasureToReceive).p50_ns, 8 * MS);
        assert_eq!(c.summary(Hop::ReceiveToFrame).p50_ns, MS);
        assert_eq!(c.summary(Hop::FrameToPrediction).p50_ns, 2 * MS);
        assert_eq!(c.summary(Hop::Sense).p50_ns, 12 * MS);
        assert_eq!(c.summary(Hop::SendLateness).p50_ns, MS);
        assert_eq!(c.summary(Hop::CommandToMotor).p50_ns, 80 * MS);
        assert_eq!(c.summary(Hop::Total).p50_ns, 92 * MS);
        // 92 ms + 10 ms margin -> 11 frames
        assert_eq!(c.recommended_horizon(10 * MS), Some(11));
    }

    #[test]
    fn the_main_job_counted_the_hot_standbys_predictions_as_shadow() {
        let mut c = Chain::new();
        let mut p = Prediction::zeroed();
        p.frame_index = 1;
        p.role = role::STANDBY;
        c.prediction(&p);
        p.role = role::SHADOW;
        c.prediction(&p);
        c.prediction(&p);
        assert_eq!(c.counts.standby_predictions, 1);
        assert_eq!(c.counts.shadow_predictions, 2);
        assert_eq!(c.counts.predictions, 0, "neither is an active prediction");
    }
}
