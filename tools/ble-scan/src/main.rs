//! `exo-ble-scan`: scans for BLE devices for a few seconds and lists them (address, name,
//! RSSI, advertised services, and which `exo-acquire --ble-profile` fits), strongest first.
//!
//! It uses the same BlueZ connection as `exo-acquire --source ble` (btleplug over the system
//! D-Bus). Without a system bus, bluetoothd or an adapter it exits with status 2 and says which
//! is missing, instead of panicking. Exit status 1 is kept for other errors.

use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use exo_acquire::hw::ble::Profile;
use exo_acquire::hw::ble::central::{self, BleError, Found};
use exo_shared::logging;

/// Lists nearby BLE devices.
#[derive(Parser, Debug)]
#[command(version, about)]
struct Args {
    /// How long to scan, seconds.
    #[arg(long, default_value_t = 5.0)]
    seconds: f64,
    /// Adapter index (0 = the first BlueZ lists, usually hci0).
    #[arg(long, default_value_t = 0)]
    adapter: usize,
    /// Only devices whose name contains this (case-insensitive).
    #[arg(long)]
    name: Option<String>,
    /// Print JSON lines instead of a table.
    #[arg(long)]
    json: bool,
}

fn main() -> ExitCode {
    logging::init();
    let args = Args::parse();
    if !(args.seconds > 0.0 && args.seconds.is_finite() && args.seconds <= 600.0) {
        eprintln!(
            "exo-ble-scan: --seconds must be between 0 and 600, got {}",
            args.seconds
        );
        return ExitCode::from(1);
    }
    match central::scan(Duration::from_secs_f64(args.seconds), args.adapter) {
        Ok((adapter, found)) => {
            let found: Vec<Found> = found
                .into_iter()
                .filter(|f| {
                    args.name.as_ref().is_none_or(|n| {
                        f.name
                            .as_deref()
                            .is_some_and(|x| x.to_lowercase().contains(&n.to_lowercase()))
                    })
                })
                .collect();
            if args.json {
                for f in &found {
                    println!("{}", json(f));
                }
            } else {
                print_table(&adapter, args.seconds, &found);
            }
            ExitCode::SUCCESS
        }
        Err(e @ (BleError::NoBus(_) | BleError::NoAdapter { .. })) => {
            eprintln!("exo-ble-scan: {e}");
            eprintln!("exo-ble-scan: see docs/hardware.md (\"BLE devices\") for the BlueZ setup");
            ExitCode::from(2)
        }
        Err(e) => {
            eprintln!("exo-ble-scan: {e}");
            ExitCode::from(1)
        }
    }
}

fn services(f: &Found) -> String {
    f.services
        .iter()
        .map(|u| match Profile::known_service(u) {
            Some(p) => format!("{u} [{p}]"),
            None => u.to_string(),
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn json(f: &Found) -> String {
    serde_json::json!({
        "address": f.address,
        "name": f.name,
        "rssi_dbm": f.rssi,
        "tx_power_dbm": f.tx_power,
        "services": f.services.iter().map(|u| u.to_string()).collect::<Vec<_>>(),
        "profile": f.services.iter().find_map(Profile::known_service),
    })
    .to_string()
}

fn print_table(adapter: &str, seconds: f64, found: &[Found]) {
    println!("{} device(s) seen in {seconds} s on {adapter}", found.len());
    if found.is_empty() {
        println!("(is the sensor on and advertising? a connected device does not advertise)");
        return;
    }
    println!("{:<17}  {:>5}  {:<24}  services", "address", "rssi", "name");
    for f in found {
        println!(
            "{:<17}  {:>5}  {:<24}  {}",
            f.address,
            f.rssi.map_or("-".to_string(), |r| r.to_string()),
            f.name.as_deref().unwrap_or("-"),
            services(f)
        );
    }
}
