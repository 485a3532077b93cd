//! Where the learner's and the discriminator's nets live: `cpu`, or a CUDA device (`cuda`,
//! `cuda:N`). The actors always run on CPU (batch-of-one inference next to the physics).
//!
//! pnp links libtorch's CPU library only, so that a machine with no GPU needs none of the CUDA
//! libraries (the CPU-lean set-up leaves them out). libtorch's CUDA backend registers itself
//! when `libtorch_cuda.so` is loaded, so [`DeviceName::open`] loads it, the first time a CUDA
//! device is asked for, from the folder `libtorch_cpu.so` was loaded from.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Deserializer, Serialize, Serializer};

#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceName {
    #[default]
    Cpu,
    Cuda(usize),
}

impl DeviceName {
    pub fn is_cpu(&self) -> bool {
        *self == DeviceName::Cpu
    }
}

impl FromStr for DeviceName {
    type Err = String;

    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceName::Cpu),
            "cuda" => Ok(DeviceName::Cuda(0)),
            _ => s
                .strip_prefix("cuda:")
                .and_then(|i| i.parse().ok())
                .map(DeviceName::Cuda)
                .ok_or_else(|| format!("unknown device `{s}`: expected `cpu`, `cuda` or `cuda:N`")),
        }
    }
}

impl fmt::Display for DeviceName {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceName::Cpu => f.write_str("cpu"),
            DeviceName::Cuda(i) => write!(f, "cuda:{i}"),
        }
    }
}

impl Serialize for DeviceName {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for DeviceName {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        String::deserialize(d)?.parse().map_err(serde::de::Error::custom)
    }
}

/// A device that cannot be used on this machine.
#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error(
        "device `{asked}`: libtorch's CUDA backend could not be loaded ({why}); the CPU-lean set-up leaves out torch's CUDA packages: set up with PNP_SETUP_GPU=1"
    )]
    NoCudaBackend { asked: DeviceName, why: String },
    #[error("device `{asked}`: libtorch sees {found} CUDA device(s) on this machine")]
    NoSuchDevice { asked: DeviceName, found: i64 },
}

#[cfg(feature = "torch")]
impl DeviceName {
    /// The libtorch device, its backend loaded; an error where this machine has no such device.
    pub fn open(self) -> Result<tch::Device, DeviceError> {
        let DeviceName::Cuda(i) = self else { return Ok(tch::Device::Cpu) };
        load_cuda_backend().map_err(|why| DeviceError::NoCudaBackend { asked: self, why })?;
        let found = tch::Cuda::device_count();
        if (i as i64) < found {
            Ok(tch::Device::Cuda(i))
        } else {
            Err(DeviceError::NoSuchDevice { asked: self, found })
        }
    }
}

/// Loads `libtorch_cuda.so` once per process (`RTLD_GLOBAL`, so its kernels and hooks register
/// with the libtorch already loaded); the error says what the dynamic loader said.
#[cfg(feature = "torch")]
fn load_cuda_backend() -> Result<(), String> {
    use std::sync::OnceLock;
    static LOADED: OnceLock<Result<(), String>> = OnceLock::new();
    LOADED
        .get_or_init(|| {
            // Beside libtorch_cpu.so first (the wheel's lib folder, however this process found
            // it), then wherever the loader looks.
            let beside = loaded_library_dir("libtorch_cpu.so").map(|d| d.join("libtorch_cuda.so"));
            let mut errors = Vec::new();
            for candidate in beside.into_iter().map(|p| p.into_os_string()).chain([std::ffi::OsString::from("libtorch_cuda.so")]) {
                // SAFETY: libtorch_cuda's initialisers only register its backend with libtorch.
                let lib = unsafe {
                    libloading::os::unix::Library::open(Some(&candidate), libloading::os::unix::RTLD_NOW | libloading::os::unix::RTLD_GLOBAL)
                };
                match lib {
                    Ok(lib) => {
                        // Kept loaded for the life of the process: its kernels are now libtorch's.
                        std::mem::forget(lib);
                        return Ok(());
                    }
                    Err(e) => errors.push(e.to_string()),
                }
            }
            Err(errors.join("; "))
        })
        .clone()
}

/// The folder a shared library of this process was loaded from (Linux: `/proc/self/maps`).
#[cfg(feature = "torch")]
fn loaded_library_dir(name: &str) -> Option<std::path::PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines().filter_map(|l| l.split_whitespace().nth(5)).map(std::path::Path::new).find(|p| p.file_name().is_some_and(|f| f == name)).and_then(|p| p.parent().map(|d| d.to_path_buf()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_print_and_refuse_what_is_not_a_device() {
        for (s, d) in [("cpu", DeviceName::Cpu), ("cuda", DeviceName::Cuda(0)), ("cuda:2", DeviceName::Cuda(2))] {
            assert_eq!(s.parse::<DeviceName>(), Ok(d));
        }
        assert_eq!(DeviceName::Cuda(0).to_string(), "cuda:0");
        assert_eq!("cuda:0".parse::<DeviceName>().unwrap().to_string().parse::<DeviceName>(), Ok(DeviceName::Cuda(0)));
        for bad in ["gpu", "cuda:", "cuda:x", "CPU", ""] {
            let e = bad.parse::<DeviceName>().unwrap_err();
            assert!(e.contains(&format!("`{bad}`")) && e.contains("cuda:N"), "{e}");
        }
    }

    #[cfg(feature = "torch")]
    #[test]
    fn the_cpu_is_always_there_and_a_missing_cuda_device_is_refused_by_name() {
        assert_eq!(DeviceName::Cpu.open().unwrap(), tch::Device::Cpu);
        // No machine this runs on has 64 GPUs: refused, whether or not the CUDA backend loads.
        let e = DeviceName::Cuda(63).open().unwrap_err().to_string();
        assert!(e.starts_with("device `cuda:63`: libtorch"), "{e}");
    }
}
