//! The live BLE link: btleplug (BlueZ over D-Bus on Linux) on its own thread.
//!
//! [`spawn`] starts a thread with a single-threaded tokio runtime. For every configured device
//! it scans until a peripheral matches the [`Selector`] (address, exact name, or name prefix
//! ending in `*`), connects, discovers the services, subscribes to the profile's
//! characteristic and feeds each notification, stamped with the host time it was taken off the
//! stream, through a [`BleSession`]. Decoded samples go to the publishing thread through the
//! non-blocking [`LiveSender`]: the BLE thread never waits for the publisher and the publisher
//! never waits for the BLE thread.
//!
//! When the notification stream ends, or the device stays silent longer than
//! [`CentralConfig::silence_timeout`] (a link dropped without an event), the device is
//! disconnected and searched for again, with a backoff from 1 s doubling to 10 s. Two devices
//! matching the same name pattern are kept apart (a peripheral claimed by one side is skipped
//! by the other).
//!
//! Setup failures (no system D-Bus, no bluetoothd, no adapter) are reported by [`spawn`]
//! itself, before any thread keeps running, so the caller can exit with a clear message.
//! [`scan`] lists nearby devices for `exo-ble-scan`.
//!
//! btleplug allocates a `Vec` per notification; that happens on the BLE thread, never on the
//! publishing thread.

use std::cell::RefCell;
use std::collections::BTreeSet;
use std::io::BufWriter;
use std::path::PathBuf;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

use btleplug::api::{
    BDAddr, Central, CharPropFlags, Manager as _, Peripheral as _, PeripheralProperties, ScanFilter,
};
use btleplug::platform::{Adapter, Manager, Peripheral};
use futures::StreamExt;
use uuid::Uuid;

use exo_shared::clock;

use super::replay::ReplayWriter;
use super::{BleSession, Profile, SessionStats};
use crate::hw::live::LiveSender;

/// Which peripheral a side connects to.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Selector {
    Address(BDAddr),
    /// Exact local name.
    Name(String),
    /// Local name prefix (given as `PREFIX*`).
    Prefix(String),
}

impl Selector {
    /// `AA:BB:CC:DD:EE:FF` → address; `NAME*` → prefix; anything else → exact name.
    pub fn parse(s: &str) -> Self {
        let s = s.trim();
        if let Ok(a) = s.parse::<BDAddr>() {
            Selector::Address(a)
        } else if let Some(p) = s.strip_suffix('*') {
            Selector::Prefix(p.to_string())
        } else {
            Selector::Name(s.to_string())
        }
    }

    pub fn matches(&self, props: &PeripheralProperties) -> bool {
        match self {
            Selector::Address(a) => props.address == *a,
            Selector::Name(n) => props.local_name.as_deref() == Some(n.as_str()),
            Selector::Prefix(p) => props
                .local_name
                .as_deref()
                .is_some_and(|n| n.starts_with(p.as_str())),
        }
    }
}

impl std::fmt::Display for Selector {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Selector::Address(a) => write!(f, "{a}"),
            Selector::Name(n) => write!(f, "\"{n}\""),
            Selector::Prefix(p) => write!(f, "\"{p}*\""),
        }
    }
}

/// One device to connect.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DeviceSpec {
    /// IMU site or foot: 0 = left, 1 = right.
    pub side: u32,
    pub selector: Selector,
}

/// Settings of the central.
#[derive(Debug, Clone)]
pub struct CentralConfig {
    pub profile: Profile,
    pub devices: Vec<DeviceSpec>,
    /// Index into the adapters BlueZ lists (0 = hci0 usually).
    pub adapter: usize,
    /// [`exo_shared::flags`] added to every sample.
    pub flags: u32,
    /// Record every notification to this file (replay format).
    pub record: Option<PathBuf>,
    /// A device silent this long is reconnected.
    pub silence_timeout: Duration,
    /// Scanning gives up (and retries after the backoff) after this long.
    pub scan_timeout: Duration,
}

impl CentralConfig {
    pub fn new(profile: Profile, devices: Vec<DeviceSpec>) -> Self {
        Self {
            profile,
            devices,
            adapter: 0,
            flags: 0,
            record: None,
            silence_timeout: Duration::from_secs(3),
            scan_timeout: Duration::from_secs(20),
        }
    }
}

/// Why the BLE link could not start.
#[derive(Debug, thiserror::Error)]
pub enum BleError {
    #[error(
        "cannot reach BlueZ on the system D-Bus ({0}); is bluetoothd running (`systemctl status bluetooth`) and the system bus up (/run/dbus/system_bus_socket)?"
    )]
    NoBus(String),
    #[error(
        "no Bluetooth adapter {index} (BlueZ lists {found}); check `bluetoothctl list` and `rfkill list`"
    )]
    NoAdapter { index: usize, found: usize },
    #[error("Bluetooth: {0}")]
    Btle(String),
    #[error("cannot create the recording {path}: {source}")]
    Record {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("cannot start the BLE thread: {0}")]
    Thread(#[source] std::io::Error),
    #[error("the BLE thread ended during setup")]
    SetupLost,
    #[error("no device configured: give --ble-left and/or --ble-right")]
    NoDevice,
}

fn btle(e: btleplug::Error) -> BleError {
    BleError::Btle(e.to_string())
}

/// Counters of the central, per configured device.
#[derive(Debug, Default, Clone)]
pub struct CentralStats {
    pub sessions: Vec<SessionStats>,
    pub connects: u64,
    pub link_losses: u64,
    /// Samples the full channel refused.
    pub refused: u64,
    pub record_errors: u64,
}

fn runtime() -> Result<tokio::runtime::Runtime, BleError> {
    tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .map_err(BleError::Thread)
}

async fn adapter(index: usize) -> Result<(Manager, Adapter), BleError> {
    let manager = Manager::new()
        .await
        .map_err(|e| BleError::NoBus(e.to_string()))?;
    let mut adapters = manager
        .adapters()
        .await
        .map_err(|e| BleError::NoBus(e.to_string()))?;
    let found = adapters.len();
    if index >= found {
        return Err(BleError::NoAdapter { index, found });
    }
    Ok((manager, adapters.swap_remove(index)))
}

/// Starts the central; returns once the adapter is open (or why it could not be).
pub fn spawn(
    cfg: CentralConfig,
    tx: LiveSender,
    stop: Arc<AtomicBool>,
) -> Result<JoinHandle<CentralStats>, BleError> {
    if cfg.devices.is_empty() {
        return Err(BleError::NoDevice);
    }
    let (ready_tx, ready_rx) = std::sync::mpsc::sync_channel::<Result<(), BleError>>(1);
    let handle = std::thread::Builder::new()
        .name("ble-central".into())
        .spawn(move || {
            let rt = match runtime() {
                Ok(rt) => rt,
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                    return CentralStats::default();
                }
            };
            rt.block_on(async move {
                let (_manager, adapter) = match adapter(cfg.adapter).await {
                    Ok(a) => a,
                    Err(e) => {
                        let _ = ready_tx.send(Err(e));
                        return CentralStats::default();
                    }
                };
                let writer = match &cfg.record {
                    Some(path) => match std::fs::File::create(path)
                        .and_then(|f| ReplayWriter::new(BufWriter::new(f), &cfg.profile))
                    {
                        Ok(w) => Some(w),
                        Err(source) => {
                            let _ = ready_tx.send(Err(BleError::Record {
                                path: path.display().to_string(),
                                source,
                            }));
                            return CentralStats::default();
                        }
                    },
                    None => None,
                };
                if let Ok(info) = adapter.adapter_info().await {
                    tracing::info!(adapter = %info, profile = %cfg.profile.name, "BLE central ready");
                }
                let _ = ready_tx.send(Ok(()));
                drop(ready_tx);
                let shared = Shared {
                    writer: RefCell::new(writer),
                    claimed: RefCell::new(BTreeSet::new()),
                    stats: RefCell::new(CentralStats {
                        sessions: vec![SessionStats::default(); cfg.devices.len()],
                        ..CentralStats::default()
                    }),
                };
                let loops = cfg
                    .devices
                    .iter()
                    .enumerate()
                    .map(|(i, d)| device_loop(&adapter, &cfg, i, d, &tx, &stop, &shared));
                futures::future::join_all(loops).await;
                let _ = adapter.stop_scan().await;
                if let Some(w) = shared.writer.borrow_mut().as_mut() {
                    let _ = w.flush();
                }
                let mut stats = shared.stats.into_inner();
                stats.refused = tx.refused();
                stats
            })
        })
        .map_err(BleError::Thread)?;
    match ready_rx.recv() {
        Ok(Ok(())) => Ok(handle),
        Ok(Err(e)) => {
            let _ = handle.join();
            Err(e)
        }
        Err(_) => {
            let _ = handle.join();
            Err(BleError::SetupLost)
        }
    }
}

type Writer = ReplayWriter<BufWriter<std::fs::File>>;

struct Shared {
    writer: RefCell<Option<Writer>>,
    claimed: RefCell<BTreeSet<BDAddr>>,
    stats: RefCell<CentralStats>,
}

async fn sleep_unless(stop: &AtomicBool, d: Duration) {
    let end = clock::now_ns() + d.as_nanos() as u64;
    while !stop.load(Ordering::Relaxed) && clock::now_ns() < end {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

async fn device_loop(
    adapter: &Adapter,
    cfg: &CentralConfig,
    index: usize,
    spec: &DeviceSpec,
    tx: &LiveSender,
    stop: &AtomicBool,
    shared: &Shared,
) {
    let mut session = BleSession::new(&cfg.profile, spec.side, cfg.flags);
    let mut backoff = Duration::from_secs(1);
    while !stop.load(Ordering::Relaxed) {
        match stream_once(adapter, cfg, spec, tx, stop, shared, &mut session).await {
            Ok(true) => backoff = Duration::from_secs(1),
            Ok(false) => {}
            Err(e) => tracing::warn!(device = %spec.selector, "BLE: {e}"),
        }
        shared.stats.borrow_mut().sessions[index] = session.stats();
        session.reset();
        if stop.load(Ordering::Relaxed) {
            break;
        }
        tracing::info!(device = %spec.selector, "reconnecting in {} s", backoff.as_secs());
        sleep_unless(stop, backoff).await;
        backoff = (backoff * 2).min(Duration::from_secs(10));
    }
    shared.stats.borrow_mut().sessions[index] = session.stats();
}

/// Finds the peripheral of `spec` (not claimed by another side) within the scan timeout.
async fn find(
    adapter: &Adapter,
    cfg: &CentralConfig,
    spec: &DeviceSpec,
    stop: &AtomicBool,
    shared: &Shared,
) -> Result<Option<Peripheral>, btleplug::Error> {
    // Already scanning (the other side) is fine.
    let _ = adapter.start_scan(ScanFilter::default()).await;
    let end = clock::now_ns() + cfg.scan_timeout.as_nanos() as u64;
    while !stop.load(Ordering::Relaxed) && clock::now_ns() < end {
        for p in adapter.peripherals().await? {
            let Ok(Some(props)) = p.properties().await else {
                continue;
            };
            if spec.selector.matches(&props) && !shared.claimed.borrow().contains(&props.address) {
                shared.claimed.borrow_mut().insert(props.address);
                return Ok(Some(p));
            }
        }
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    Ok(None)
}

/// One connection: returns Ok(true) after streaming (link lost or stop), Ok(false) when the
/// device was not found.
async fn stream_once(
    adapter: &Adapter,
    cfg: &CentralConfig,
    spec: &DeviceSpec,
    tx: &LiveSender,
    stop: &AtomicBool,
    shared: &Shared,
    session: &mut BleSession,
) -> Result<bool, btleplug::Error> {
    let Some(p) = find(adapter, cfg, spec, stop, shared).await? else {
        if !stop.load(Ordering::Relaxed) {
            tracing::warn!(
                device = %spec.selector,
                "not found within {} s of scanning",
                cfg.scan_timeout.as_secs()
            );
        }
        return Ok(false);
    };
    let address = p.address();
    let r = stream_peripheral(&p, cfg, spec, tx, stop, shared, session).await;
    let _ = p.disconnect().await;
    shared.claimed.borrow_mut().remove(&address);
    r.map(|()| true)
}

async fn stream_peripheral(
    p: &Peripheral,
    cfg: &CentralConfig,
    spec: &DeviceSpec,
    tx: &LiveSender,
    stop: &AtomicBool,
    shared: &Shared,
    session: &mut BleSession,
) -> Result<(), btleplug::Error> {
    let address = p.address();
    if !p.is_connected().await? {
        p.connect().await?;
    }
    p.discover_services().await?;
    let chars = p.characteristics();
    let want: Uuid = cfg.profile.characteristic;
    let ch = chars
        .iter()
        .find(|c| c.uuid == want && c.service_uuid == cfg.profile.service)
        .or_else(|| chars.iter().find(|c| c.uuid == want))
        .cloned()
        .ok_or(btleplug::Error::NoSuchCharacteristic)?;
    if !ch
        .properties
        .intersects(CharPropFlags::NOTIFY | CharPropFlags::INDICATE)
    {
        return Err(btleplug::Error::NotSupported(format!(
            "characteristic {want} does not notify (properties {:?})",
            ch.properties
        )));
    }
    let mut stream = p.notifications().await?;
    p.subscribe(&ch).await?;
    shared.stats.borrow_mut().connects += 1;
    tracing::info!(%address, side = spec.side, characteristic = %want, "BLE streaming");
    let mut last = clock::now_ns();
    let mut tick = tokio::time::interval(Duration::from_millis(200));
    let silence = cfg.silence_timeout.as_nanos() as u64;
    loop {
        tokio::select! {
            n = stream.next() => match n {
                Some(v) if v.uuid == want => {
                    let t = clock::now_ns();
                    last = t;
                    if let Some(w) = shared.writer.borrow_mut().as_mut()
                        && w.write(t, spec.side, &v.value).is_err()
                    {
                        shared.stats.borrow_mut().record_errors += 1;
                    }
                    tracing::trace!(%address, bytes = v.value.len(), "notification");
                    session.feed(&v.value, t, |r| {
                        tx.send(r);
                    });
                }
                Some(_) => {}
                None => {
                    tracing::warn!(%address, "notification stream ended (link lost)");
                    shared.stats.borrow_mut().link_losses += 1;
                    return Ok(());
                }
            },
            _ = tick.tick() => {
                if stop.load(Ordering::Relaxed) {
                    let _ = p.unsubscribe(&ch).await;
                    return Ok(());
                }
                if clock::now_ns().saturating_sub(last) > silence {
                    let connected = p.is_connected().await.unwrap_or(false);
                    tracing::warn!(%address, connected, "no notification for {} ms", silence / 1_000_000);
                    shared.stats.borrow_mut().link_losses += 1;
                    return Ok(());
                }
            }
        }
    }
}

/// A device seen while scanning.
#[derive(Debug, Clone, PartialEq)]
pub struct Found {
    pub address: String,
    pub name: Option<String>,
    pub rssi: Option<i16>,
    pub tx_power: Option<i16>,
    pub services: Vec<Uuid>,
}

/// Scans for `duration` on adapter `index`; returns the adapter's description and the devices,
/// strongest signal first.
pub fn scan(duration: Duration, index: usize) -> Result<(String, Vec<Found>), BleError> {
    runtime()?.block_on(async {
        let (_m, adapter) = adapter(index).await?;
        let info = adapter
            .adapter_info()
            .await
            .unwrap_or_else(|_| format!("adapter {index}"));
        adapter
            .start_scan(ScanFilter::default())
            .await
            .map_err(btle)?;
        tokio::time::sleep(duration).await;
        let mut found = Vec::new();
        for p in adapter.peripherals().await.map_err(btle)? {
            if let Ok(Some(props)) = p.properties().await {
                found.push(Found {
                    address: props.address.to_string(),
                    name: props.local_name,
                    rssi: props.rssi,
                    tx_power: props.tx_power_level,
                    services: props.services,
                });
            }
        }
        let _ = adapter.stop_scan().await;
        found.sort_by_key(|f| std::cmp::Reverse(f.rssi.unwrap_or(i16::MIN)));
        Ok((info, found))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn selectors_parse_and_match() {
        let a = Selector::parse("AA:BB:CC:DD:EE:FF");
        assert!(matches!(a, Selector::Address(_)));
        assert_eq!(Selector::parse("WT901*"), Selector::Prefix("WT901".into()));
        assert_eq!(
            Selector::parse(" Insole-L "),
            Selector::Name("Insole-L".into())
        );
        let props = PeripheralProperties {
            address: "AA:BB:CC:DD:EE:FF".parse().unwrap(),
            local_name: Some("WT901BLE68".into()),
            ..PeripheralProperties::default()
        };
        assert!(a.matches(&props));
        assert!(Selector::parse("WT901*").matches(&props));
        assert!(!Selector::parse("WT901").matches(&props));
        assert!(Selector::parse("WT901BLE68").matches(&props));
        assert_eq!(Selector::parse("WT*").to_string(), "\"WT*\"");
    }

    #[test]
    fn spawn_without_devices_is_refused() {
        let (tx, _rx) = crate::hw::live::channel();
        let e = spawn(
            CentralConfig::new(Profile::wt901(), vec![]),
            tx,
            Arc::new(AtomicBool::new(false)),
        )
        .unwrap_err();
        assert!(matches!(e, BleError::NoDevice));
    }
}
