//! Every service name of the pipeline with its quality of service.
//!
//! iceoryx2 fixes a service's limits when the first process creates it; later openers that ask
//! for more fail. Every process therefore takes the settings from here (through
//! [`crate::bus::Bus`]), whichever of them happens to start first.

use crate::payload::*;

/// A publish-subscribe topic: its name, payload type and limits. Each topic is paired with an
/// event service that publishers notify after sending; usually it has the topic's name, but
/// topics read together by one consumer share one (the raw streams: the resampler sleeps on a
/// single listener and any raw sample wakes it).
pub struct Topic<T> {
    /// Service name (without the bus prefix, which goes into the iceoryx2 config).
    pub name: &'static str,
    /// Name of the event service publishers notify.
    pub event: &'static str,
    /// Largest subscriber buffer the service allows.
    pub max_buffer: usize,
    /// Buffer a control-path subscriber asks for (observers ask for less, see `Bus::observe`).
    pub buffer: usize,
    /// Publishers at once: a restarted or swapped-in process overlaps with the old one.
    pub max_publishers: usize,
    /// Subscribers at once: the consumer stage plus observers (probe, recorder, console).
    pub max_subscribers: usize,
    /// Samples the service keeps for late joiners (a subscriber asks for them with
    /// `Bus::subscriber_with_history`): the last frames for a predictor that starts during a
    /// live swap or after a crash, the latest control state.
    pub history: usize,
    _t: core::marker::PhantomData<fn() -> T>,
}

impl<T> Topic<T> {
    const fn new(
        name: &'static str,
        event: &'static str,
        buffer: usize,
        max_publishers: usize,
        max_subscribers: usize,
    ) -> Self {
        Self {
            name,
            event,
            max_buffer: buffer,
            buffer,
            max_publishers,
            max_subscribers,
            history: 0,
            _t: core::marker::PhantomData,
        }
    }

    /// Keeps the last `history` samples; a subscriber that asks for them all needs a buffer
    /// that holds them, so the largest allowed buffer grows to fit.
    const fn with_history(mut self, history: usize) -> Self {
        self.history = history;
        if self.max_buffer < history {
            self.max_buffer = history;
        }
        self
    }
}

/// The event service both raw streams notify.
pub const RAW_EVENT: &str = "exo/raw";

/// Raw IMU samples, 1000 Hz per sensor, delivered in radio bursts.
///
/// The service keeps the last [`IMU_HISTORY`] samples, so a resampler restarted after a crash
/// rebuilds the frames it had not published yet from the raw stream instead of leaving a hole
/// in the frame sequence (which would restart the predictor's window).
pub const IMU: Topic<ImuSample> =
    Topic::new("exo/raw/imu", RAW_EVENT, 1024, 4, 8).with_history(IMU_HISTORY);
/// Raw IMU samples kept for a restarted resampler: 0.5 s of two IMUs at 1000 Hz.
pub const IMU_HISTORY: usize = 1000;
/// Raw insole samples, 200 Hz per foot; the last [`PLANTAR_HISTORY`] are kept like the IMU's.
pub const PLANTAR: Topic<PlantarSample> =
    Topic::new("exo/raw/plantar", RAW_EVENT, 256, 4, 8).with_history(PLANTAR_HISTORY);
/// Raw insole samples kept for a restarted resampler: 0.5 s of both feet at 200 Hz.
pub const PLANTAR_HISTORY: usize = 200;
/// 100 Hz frames from the resampler.
///
/// The service keeps the last [`FRAME_HISTORY`] frames, so a predictor that starts later (a live
/// swap, a restart after a crash) fills its window at once instead of waiting n frames, and its
/// mounting check has seen the last strides.
pub const FRAMES: Topic<Frame> =
    Topic::new("exo/frames", "exo/frames", 128, 4, 10).with_history(FRAME_HISTORY);
/// Frames kept for late joiners: 4 s, the window of any model up to n = 400 and, mid-walk, the
/// last two or more strides (a new predictor's mounting check judges the swing on them at once
/// instead of trusting a sensor whose strides it has not seen).
pub const FRAME_HISTORY: usize = 400;
/// Predictions, one per frame per predictor: the active one, its hot standby, a swap's
/// candidate, and the dead publisher of a crashed predictor until its node is cleaned.
pub const PREDICTIONS: Topic<Prediction> =
    Topic::new("exo/predictions", "exo/predictions", 128, 6, 8);
/// Assist commands written to the board (for observers).
pub const COMMANDS: Topic<AssistCommand> = Topic::new("exo/commands", "exo/commands", 64, 4, 8);
/// Actuator and board events (for observers).
pub const ACTUATOR_EVENTS: Topic<ActuatorEvent> =
    Topic::new("exo/actuator-events", "exo/actuator-events", 256, 4, 8);

/// The supervisor's control state (handover to a new predictor, e-stop). Latest wins; the
/// last one is kept for processes that start later.
pub const CONTROL: Topic<Control> =
    Topic::new("exo/control", "exo/control", 8, 2, 8).with_history(1);

/// Probe requests of `latency-probe --active` to `acquire` (rare; never on the control path's
/// critical section: `acquire` only peeks at it between bursts).
pub const PROBE: Topic<ProbeRequest> = Topic::new("exo/probe", "exo/probe", 16, 2, 4);

/// Event id a publisher notifies with after a send.
pub const EVENT_DATA: usize = 1;
/// Event id iceoryx2 emits when a notifier's process died.
pub const EVENT_NOTIFIER_DEAD: usize = 254;
