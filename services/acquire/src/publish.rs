//! Paced publishing of raw samples.

use exo_resample::Raw;
use exo_shared::bus::{BusError, Pub};
use exo_shared::payload::{ImuSample, PlantarSample};
use exo_shared::{clock, shutdown::Shutdown};

/// Counters of a publishing run.
#[derive(Debug, Default, Clone, Copy)]
pub struct Published {
    pub imu: u64,
    pub plantar: u64,
    /// Wake-ups (one per radio burst).
    pub bursts: u64,
}

/// Publishes `samples` (ordered by receipt time) at their receipt time on the host clock,
/// scaled by `speed` around the first sample (`speed` 2 = twice as fast). Samples that arrive
/// together (one radio burst) are sent together and the subscribers are woken once. `t_recv_ns`
/// is set to the actual publish-side receipt time; the measurement times are left as they are.
/// Stops at the end of `samples`, when `shutdown` is requested, or at `until_ns`.
pub fn run(
    samples: impl Iterator<Item = Raw>,
    imu: &Pub<ImuSample>,
    plantar: &Pub<PlantarSample>,
    speed: f64,
    shutdown: &Shutdown,
    until_ns: Option<u64>,
) -> Result<Published, BusError> {
    let mut out = Published::default();
    let mut samples = samples.peekable();
    let Some(first) = samples.peek() else {
        return Ok(out);
    };
    let origin = first.t_recv_ns();
    let start = clock::now_ns().max(origin);
    let pace = |t: u64| -> u64 {
        if speed == 1.0 {
            t.max(start)
        } else {
            start + ((t.saturating_sub(origin)) as f64 / speed) as u64
        }
    };
    let (mut pending_imu, mut pending_plantar) = (false, false);
    while let Some(s) = samples.next() {
        if shutdown.requested() {
            break;
        }
        let due = pace(s.t_recv_ns());
        if until_ns.is_some_and(|u| due > u) {
            break;
        }
        clock::sleep_until_ns(due);
        match s {
            Raw::Imu(v) => {
                imu.send_stamped_quiet(v, |v, now| {
                    if speed != 1.0 {
                        v.t_recv_ns = now;
                    }
                    v.t_pub_ns = now
                })?;
                pending_imu = true;
                out.imu += 1;
            }
            Raw::Plantar(v) => {
                plantar.send_stamped_quiet(v, |v, now| {
                    if speed != 1.0 {
                        v.t_recv_ns = now;
                    }
                    v.t_pub_ns = now
                })?;
                pending_plantar = true;
                out.plantar += 1;
            }
        }
        // End of a burst: the next sample is due later. Wake the subscribers once.
        let burst_over = samples
            .peek()
            .is_none_or(|n| pace(n.t_recv_ns()) > clock::now_ns());
        if burst_over {
            if pending_imu {
                imu.notify()?;
            }
            if pending_plantar {
                plantar.notify()?;
            }
            pending_imu = false;
            pending_plantar = false;
            out.bursts += 1;
        }
    }
    if pending_imu {
        imu.notify()?;
    }
    if pending_plantar {
        plantar.notify()?;
    }
    Ok(out)
}
