//! Wiring: opens the buses a config names and puts its arms on them. It sits
//! above `config`, `group` and `sim`, so `group` needs neither the root
//! config nor the simulator.

use super::arm::Arm;
use super::bus::{BusConfig, BusError, CanBus};
use super::clock::SystemClock;
use super::config::PiperConfig;
use super::group::ArmGroup;
use super::twin::{spawn_realtime, twin_on_new_bus, TwinConfig, TwinThread};

/// Opens one configured bus. `Sim` starts a real-time simulated arm, returned
/// alongside so that it lives as long as the bus is used.
pub fn open_bus(
    bus: &BusConfig,
    sim: &TwinConfig,
) -> Result<(Box<dyn CanBus>, Option<TwinThread>), BusError> {
    match bus {
        #[cfg(target_os = "linux")]
        BusConfig::Socketcan { interface } => Ok((
            Box::new(super::bus::socketcan::SocketCanBus::open(interface)?),
            None,
        )),
        #[cfg(not(target_os = "linux"))]
        BusConfig::Socketcan { .. } => Err(BusError::Unsupported("SocketCAN")),
        BusConfig::Slcan {
            device,
            bitrate,
            serial_baud,
        } => Ok((
            Box::new(super::bus::slcan::SlcanBus::open(
                device,
                *bitrate,
                *serial_baud,
            )?),
            None,
        )),
        BusConfig::Sim => {
            let (shared, endpoint) = twin_on_new_bus(sim.clone());
            Ok((Box::new(endpoint), Some(spawn_realtime(shared))))
        }
    }
}

/// The arms of a config on the wall clock. With `force_sim`, every arm gets a
/// simulated twin instead of its configured bus (`fibvla-piper … --sim`).
pub struct Connected {
    /// The arms, in config order.
    pub arms: ArmGroup<Box<dyn CanBus>, SystemClock>,
    /// Keep alive while the arms are used (dropping stops the simulators).
    pub sims: Vec<TwinThread>,
}

/// Opens every `[[arm]]`'s bus (or a simulated twin) and makes its [`Arm`],
/// disabled. Fails on the first bus that cannot be opened.
pub fn connect(cfg: &PiperConfig, force_sim: bool) -> Result<Connected, BusError> {
    let clock = SystemClock::new();
    let mut arms = Vec::new();
    let mut sims = Vec::new();
    for a in &cfg.arms {
        let bus_cfg = if force_sim { &BusConfig::Sim } else { &a.bus };
        let (bus, sim) = open_bus(bus_cfg, &cfg.sim)?;
        sims.extend(sim);
        arms.push(Arm::new(bus, clock.clone(), a, &cfg.safety, &cfg.watchdog));
    }
    Ok(Connected {
        arms: ArmGroup::new(arms),
        sims,
    })
}
