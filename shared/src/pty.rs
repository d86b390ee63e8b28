//! A device emulated on a pseudo-terminal, as the built-in sensors and boards are (the TSND151
//! of `exo-acquire`, the motor board of `exo-actuate`): [`pair`] makes the pty, [`Thread`]
//! runs the device on the master side, and the driver under test opens the slave path exactly
//! like a serial device.
//!
//! The device's loop ([`serve`]): its [`Device::tick`] (what is due: frames to send, timers),
//! then a read of the host's bytes with a timeout up to the tick's next deadline, each chunk
//! handed to [`Device::on_bytes`] with the time it was read; until the thread is asked to stop,
//! then [`Device::finish`]. A pty has no baud timing: no wire delay is added.

use std::io::{self, Read};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::Duration;

use serialport::{SerialPort, TTYPort};

use crate::clock;

/// `TTYPort::pair()` is not thread-safe (`ptsname`): every pair of the process is made under
/// this lock.
static PAIR_LOCK: Mutex<()> = Mutex::new(());

/// The shortest read timeout of [`serve`] (a deadline due now must not make the loop spin).
pub const MIN_WAIT: Duration = Duration::from_micros(200);
/// The longest: the loop sees a stop request within this.
pub const MAX_WAIT: Duration = Duration::from_millis(20);

/// Making a pty failed.
#[derive(Debug, thiserror::Error)]
pub enum PtyError {
    #[error("cannot create a pseudo-terminal: {0}")]
    Pair(#[source] serialport::Error),
    #[error("the pseudo-terminal has no slave path")]
    NoSlavePath,
    #[error("cannot start the emulator thread: {0}")]
    Thread(#[source] io::Error),
}

/// A pty: (master, slave, the slave's path). Keep the slave open while the device runs (the
/// master reads EOF/EIO when no slave is open).
pub fn pair() -> Result<(TTYPort, TTYPort, String), PtyError> {
    let (master, slave) = {
        let _guard = PAIR_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        TTYPort::pair().map_err(PtyError::Pair)?
    };
    let path = slave.name().ok_or(PtyError::NoSlavePath)?;
    Ok((master, slave, path))
}

/// An emulated device on the master side of a pty.
pub trait Device: Send + 'static {
    /// The master side it reads from and writes to.
    fn port(&mut self) -> &mut TTYPort;
    /// Does what is due at `now_ns` and returns when it next needs to run without input
    /// (CLOCK_MONOTONIC ns; [`serve`] waits between [`MIN_WAIT`] and [`MAX_WAIT`]).
    fn tick(&mut self, now_ns: u64) -> u64;
    /// Bytes the host wrote, read at `t_ns`.
    fn on_bytes(&mut self, bytes: &[u8], t_ns: u64);
    /// The thread is stopping (motors to zero, a last publication).
    fn finish(&mut self) {}
}

/// The device's loop until `stop` (see the module's text).
pub fn serve<D: Device>(device: &mut D, stop: &AtomicBool) {
    let mut buf = [0u8; 512];
    while !stop.load(Ordering::Relaxed) {
        let now = clock::now_ns();
        let deadline = device.tick(now);
        let wait = Duration::from_nanos(deadline.saturating_sub(clock::now_ns()))
            .clamp(MIN_WAIT, MAX_WAIT);
        let _ = device.port().set_timeout(wait);
        match device.port().read(&mut buf) {
            Ok(0) => std::thread::sleep(Duration::from_millis(1)),
            Ok(n) => device.on_bytes(&buf[..n], clock::now_ns()),
            Err(e)
                if matches!(
                    e.kind(),
                    io::ErrorKind::TimedOut | io::ErrorKind::Interrupted
                ) => {}
            Err(e) => {
                tracing::trace!("emulated device read: {e}");
                std::thread::sleep(Duration::from_millis(2));
            }
        }
    }
    device.finish();
}

/// State a device's thread and its handle share: a mutex whose lock survives a panic of the
/// other side (what is left is plain data; keep using it).
#[derive(Debug, Default)]
pub struct State<T>(Mutex<T>);

impl<T> State<T> {
    pub fn new(value: T) -> Self {
        Self(Mutex::new(value))
    }

    pub fn lock(&self) -> MutexGuard<'_, T> {
        self.0.lock().unwrap_or_else(|e| e.into_inner())
    }
}

/// The thread running a [`Device`]; dropping it stops the device and waits for it.
pub struct Thread {
    stop: Arc<AtomicBool>,
    handle: Option<JoinHandle<()>>,
}

impl Thread {
    /// Runs `device` on a thread called `name`.
    pub fn spawn<D: Device>(name: &str, mut device: D) -> Result<Self, PtyError> {
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let handle = std::thread::Builder::new()
            .name(name.into())
            .spawn(move || serve(&mut device, &flag))
            .map_err(PtyError::Thread)?;
        Ok(Self {
            stop,
            handle: Some(handle),
        })
    }

    /// Whether the device still runs.
    pub fn is_running(&self) -> bool {
        self.handle.as_ref().is_some_and(|t| !t.is_finished())
    }

    /// Stops the device ([`Device::finish`] included) and waits for it.
    pub fn stop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.handle.take() {
            let _ = t.join();
        }
    }
}

impl Drop for Thread {
    fn drop(&mut self) {
        self.stop();
    }
}

#[cfg(test)]
mod tests {
    use std::io::Write;
    use std::sync::mpsc;

    use super::*;

    /// Echoes what it reads, upper-cased, and counts its ticks.
    struct Echo {
        master: TTYPort,
        _slave: TTYPort,
        ticks: mpsc::Sender<()>,
        finished: mpsc::Sender<()>,
    }

    impl Device for Echo {
        fn port(&mut self) -> &mut TTYPort {
            &mut self.master
        }
        fn tick(&mut self, now_ns: u64) -> u64 {
            let _ = self.ticks.send(());
            now_ns + 1_000_000
        }
        fn on_bytes(&mut self, bytes: &[u8], _t_ns: u64) {
            let _ = self.master.write_all(&bytes.to_ascii_uppercase());
        }
        fn finish(&mut self) {
            let _ = self.finished.send(());
        }
    }

    #[test]
    fn a_device_answers_on_its_pty_ticks_and_finishes_when_stopped() {
        let (master, slave, path) = pair().unwrap();
        let (ticks, tick_rx) = mpsc::channel();
        let (finished, finished_rx) = mpsc::channel();
        let mut thread = Thread::spawn(
            "echo",
            Echo {
                master,
                _slave: slave,
                ticks,
                finished,
            },
        )
        .unwrap();
        let mut host = serialport::new(&path, 115_200)
            .timeout(Duration::from_secs(2))
            .open_native()
            .unwrap();
        host.write_all(b"stop").unwrap();
        let mut got = [0u8; 4];
        host.read_exact(&mut got).unwrap();
        assert_eq!(&got, b"STOP");
        // a 1 ms deadline: ticks keep coming without input
        for _ in 0..5 {
            tick_rx.recv_timeout(Duration::from_secs(2)).unwrap();
        }
        assert!(thread.is_running());
        thread.stop();
        assert!(!thread.is_running());
        finished_rx
            .try_recv()
            .expect("finish ran before stop returned");
    }
}
