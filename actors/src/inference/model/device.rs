//! Where models run: `--device cpu|cuda:N|metal` (config key `device`). Serving, training and
//! the policy-based encoders open the same [`DeviceSpec`]; the dtype follows the device
//! ([`super::tensors::default_dtype`]: f32 on the CPU, bf16 on CUDA). A GPU named on a build
//! without its feature is a clear error naming the feature to build with.

use std::fmt;
use std::str::FromStr;

use candle_core::Device;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A device, as the user names it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(into = "String", try_from = "String")]
pub enum DeviceSpec {
    #[default]
    Cpu,
    /// CUDA device N (`cuda` is `cuda:0`).
    Cuda(usize),
    Metal,
}

#[derive(Debug, Error, PartialEq)]
pub enum DeviceError {
    #[error("unknown device {0:?} (expected cpu, cuda, cuda:N or metal)")]
    Unknown(String),
    #[error("{spec} needs a build with the `{feature}` feature: cargo build --release --features {feature}")]
    NotBuilt {
        spec: DeviceSpec,
        feature: &'static str,
    },
    #[error("opening {spec}: {detail}")]
    Open { spec: DeviceSpec, detail: String },
}

impl FromStr for DeviceSpec {
    type Err = DeviceError;

    fn from_str(s: &str) -> Result<DeviceSpec, DeviceError> {
        let t = s.trim().to_ascii_lowercase();
        match t.as_str() {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" | "gpu" => Ok(DeviceSpec::Cuda(0)),
            "metal" => Ok(DeviceSpec::Metal),
            _ => t
                .strip_prefix("cuda:")
                .and_then(|n| n.parse().ok())
                .map(DeviceSpec::Cuda)
                .ok_or_else(|| DeviceError::Unknown(s.to_string())),
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => f.write_str("cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
            DeviceSpec::Metal => f.write_str("metal"),
        }
    }
}

impl From<DeviceSpec> for String {
    fn from(d: DeviceSpec) -> String {
        d.to_string()
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = DeviceError;

    fn try_from(s: String) -> Result<DeviceSpec, DeviceError> {
        s.parse()
    }
}

impl DeviceSpec {
    /// The feature this device needs, and whether this build has it.
    fn feature(&self) -> Option<(&'static str, bool)> {
        match self {
            DeviceSpec::Cpu => None,
            DeviceSpec::Cuda(_) => Some(("cuda", cfg!(feature = "cuda"))),
            DeviceSpec::Metal => Some(("metal", cfg!(feature = "metal"))),
        }
    }

    /// Checks that this build can open the device, without opening it.
    pub fn check(&self) -> Result<(), DeviceError> {
        match self.feature() {
            Some((feature, false)) => Err(DeviceError::NotBuilt {
                spec: *self,
                feature,
            }),
            _ => Ok(()),
        }
    }

    /// Opens the device.
    pub fn open(&self) -> Result<Device, DeviceError> {
        self.check()?;
        let open = |r: candle_core::Result<Device>| {
            r.map_err(|e| DeviceError::Open {
                spec: *self,
                detail: e.to_string(),
            })
        };
        match self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => open(Device::new_cuda(*n)),
            DeviceSpec::Metal => open(Device::new_metal(0)),
        }
    }
}

/// Fixes candle's CPU thread count once, to the value candle itself would choose. candle 0.11.1
/// asks for it before every parallel op and, unless `RAYON_NUM_THREADS` (or `CANDLE_CPU_MASK`)
/// is set, re-reads /proc/cpuinfo each time (`num_cpus::get_physical`): on the 2-core machine
/// that was 58% of sega-tiny's batch-1 decode time. A count the user set is kept.
pub fn fix_cpu_threads() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        let set = |name| std::env::var_os(name).is_some_and(|v| !v.is_empty());
        if !set("RAYON_NUM_THREADS") && !set("CANDLE_CPU_MASK") {
            let n = candle_core::utils::get_num_threads();
            std::env::set_var("RAYON_NUM_THREADS", n.to_string());
        }
    });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_parse_print_and_round_trip() {
        for (s, d) in [
            ("cpu", DeviceSpec::Cpu),
            ("CUDA", DeviceSpec::Cuda(0)),
            ("cuda:3", DeviceSpec::Cuda(3)),
            ("metal", DeviceSpec::Metal),
        ] {
            assert_eq!(s.parse::<DeviceSpec>(), Ok(d));
            assert_eq!(d.to_string().parse::<DeviceSpec>(), Ok(d));
        }
        assert_eq!(
            serde_json::to_string(&DeviceSpec::Cuda(1)).unwrap(),
            "\"cuda:1\""
        );
        for bad in ["tpu", "cuda:", "cuda:x", ""] {
            assert!(
                matches!(bad.parse::<DeviceSpec>(), Err(DeviceError::Unknown(_))),
                "{bad}"
            );
        }
    }

    #[test]
    fn the_cpu_opens_and_a_gpu_this_build_lacks_names_its_feature() {
        assert!(matches!(DeviceSpec::Cpu.open(), Ok(Device::Cpu)));
        if !cfg!(feature = "cuda") {
            let e = DeviceSpec::Cuda(0).open().unwrap_err();
            assert_eq!(
                e.to_string(),
                "cuda:0 needs a build with the `cuda` feature: cargo build --release --features cuda"
            );
        }
        if !cfg!(feature = "metal") {
            assert!(DeviceSpec::Metal
                .check()
                .unwrap_err()
                .to_string()
                .contains("`metal` feature"));
        }
    }
}
