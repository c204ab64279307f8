//! Device selection shared by every command and config: `cpu`, `cuda` (GPU 0) or `cuda:N`.
//!
//! One parser ([`DeviceSpec::from_str`]) for the `--device` flags and `train.device`, and one way
//! to open the device ([`DeviceSpec::open`]) whose error is a single line that says what is
//! missing: a build without the `cuda` feature, or no usable GPU / CUDA driver.

use std::fmt;
use std::str::FromStr;

use anyhow::{bail, Result};
use candle_core::Device;

/// A device as named on the command line or in a config.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DeviceSpec {
    /// The CPU (candle's CPU backend).
    #[default]
    Cpu,
    /// CUDA GPU `N` (`cuda` is `cuda:0`).
    Cuda(usize),
}

impl FromStr for DeviceSpec {
    type Err = String;

    /// Parses `cpu`, `cuda` or `cuda:N`; the error names the value and the accepted forms.
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "cpu" => Ok(DeviceSpec::Cpu),
            "cuda" => Ok(DeviceSpec::Cuda(0)),
            _ => match s.strip_prefix("cuda:") {
                Some(n) => n.parse().map(DeviceSpec::Cuda).map_err(|_| {
                    format!("device {s:?}: the GPU index {n:?} is not a number (expected cuda:N)")
                }),
                None => Err(format!("device {s:?} is not one of cpu, cuda, cuda:N")),
            },
        }
    }
}

impl fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            DeviceSpec::Cpu => write!(f, "cpu"),
            DeviceSpec::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

/// True when this binary was built with candle's CUDA backend (`--features cuda`).
pub fn cuda_compiled() -> bool {
    candle_core::utils::cuda_is_available()
}

impl DeviceSpec {
    /// Whether this names a GPU.
    pub fn is_cuda(&self) -> bool {
        matches!(self, DeviceSpec::Cuda(_))
    }

    /// Opens the device. Errors (one line each): the binary lacks the `cuda` feature, or the
    /// CUDA driver finds no such GPU (no driver, no GPU, an index past the last GPU).
    pub fn open(&self) -> Result<Device> {
        match *self {
            DeviceSpec::Cpu => Ok(Device::Cpu),
            DeviceSpec::Cuda(n) => {
                if !cuda_compiled() {
                    bail!(
                        "device {self}: this fantasyvln was built without CUDA (build it with \
                         tools/gpu/build.sh, or cargo build --release --features cuda)"
                    );
                }
                Device::new_cuda(n).map_err(|e| {
                    // candle appends a backtrace on the following lines: the first says why.
                    let text = e.to_string();
                    let why = text.lines().next().unwrap_or_default();
                    anyhow::anyhow!(
                        "device {self}: no usable CUDA GPU (is the NVIDIA driver's libcuda.so.1 \
                         there and GPU {n} visible?): {}",
                        why.trim()
                    )
                })
            }
        }
    }
}

/// Parses and opens `name` in one go (a config's `*.device` string); errors name `what` (the
/// field or flag) and the value.
pub fn open_named(what: &str, name: &str) -> Result<Device> {
    let spec: DeviceSpec = name
        .parse()
        .map_err(|e: String| anyhow::anyhow!("{what}: {e}"))?;
    spec.open().map_err(|e| anyhow::anyhow!("{what}: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_parse_and_bad_ones_are_named() {
        assert_eq!("cpu".parse::<DeviceSpec>(), Ok(DeviceSpec::Cpu));
        assert_eq!("cuda".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(0)));
        assert_eq!("cuda:3".parse::<DeviceSpec>(), Ok(DeviceSpec::Cuda(3)));
        assert_eq!(DeviceSpec::Cuda(3).to_string(), "cuda:3");
        let e = "cuda:x".parse::<DeviceSpec>().unwrap_err();
        assert!(e.contains("cuda:x") && e.contains("cuda:N"), "{e}");
        let e = "gpu".parse::<DeviceSpec>().unwrap_err();
        assert!(e.contains("\"gpu\"") && e.contains("cpu, cuda"), "{e}");
        assert!("cuda:-1".parse::<DeviceSpec>().is_err());
    }

    #[test]
    fn cpu_opens_and_cuda_fails_in_one_line_without_a_gpu() {
        assert!(DeviceSpec::Cpu.open().unwrap().is_cpu());
        // On a CPU build (or a CUDA build on a machine without a GPU) `cuda` is an error of one
        // line that names the device; where a GPU is present it opens.
        match DeviceSpec::Cuda(0).open() {
            Ok(d) => assert!(d.is_cuda()),
            Err(e) => {
                let msg = format!("{e:#}");
                assert!(msg.starts_with("device cuda:0: "), "{msg}");
                assert!(!msg.contains('\n'), "{msg}");
                if !cuda_compiled() {
                    assert!(msg.contains("built without CUDA"), "{msg}");
                }
            }
        }
        let e = open_named("train.device", "cuda:x")
            .unwrap_err()
            .to_string();
        assert!(
            e.starts_with("train.device: ") && e.contains("cuda:x"),
            "{e}"
        );
    }
}
