//! Run-time choice of the burn backend.
//!
//! Library crates are generic over the backend; this is the one place that names concrete ones.
//! Each backend is a cargo feature (`ndarray`, the default; `flex`; `wgpu`); choosing one that
//! was not compiled in, or `wgpu` without a usable adapter, is a clear error rather than a panic.

use anyhow::Result;
use burn::tensor::backend::{Backend, Device, DeviceId};
use sslcounter_render::RenderAutodiff;

/// The backends this command line knows about.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BackendChoice {
    /// burn-ndarray on the CPU (default build; what CI runs).
    Ndarray,
    /// burn-flex, burn's faster pure-Rust CPU backend (build with `--features flex`).
    Flex,
    /// burn-wgpu on a GPU through Vulkan, Metal or DirectX (build with `--features wgpu`).
    Wgpu,
}

impl BackendChoice {
    /// The backends compiled into this binary.
    pub fn compiled() -> Vec<BackendChoice> {
        let mut out = Vec::new();
        if cfg!(feature = "ndarray") {
            out.push(BackendChoice::Ndarray);
        }
        if cfg!(feature = "flex") {
            out.push(BackendChoice::Flex);
        }
        if cfg!(feature = "wgpu") {
            out.push(BackendChoice::Wgpu);
        }
        out
    }

    /// The lowercase name used on the command line.
    pub fn name(self) -> &'static str {
        match self {
            BackendChoice::Ndarray => "ndarray",
            BackendChoice::Flex => "flex",
            BackendChoice::Wgpu => "wgpu",
        }
    }
}

/// A piece of work to run on whichever backend the user chose. `B` is the autodiff-wrapped
/// backend; inference code uses `B::InnerBackend` or `model.valid()`.
pub trait BackendJob {
    /// What the job returns.
    type Output;
    /// Runs the job on backend `B` and its default device.
    fn run<B: RenderAutodiff>(self, device: B::Device, backend_name: &str) -> Result<Self::Output>;
}

/// The devices of `n` data-parallel peers on backend `B`: the default device alone for one;
/// for several, GPUs `0..n` with wgpu (its discrete GPUs), else `n` devices of the default's
/// kind (on the CPU backends that is the one CPU device, shared by `n` threads).
pub fn peer_devices<B: Backend>(
    choice: BackendChoice,
    default: &B::Device,
    n: usize,
) -> Result<Vec<B::Device>> {
    if n == 0 {
        anyhow::bail!("--devices must be at least 1");
    }
    if n == 1 {
        return Ok(vec![default.clone()]);
    }
    let type_id = match choice {
        BackendChoice::Wgpu => 0,
        BackendChoice::Ndarray | BackendChoice::Flex => default.to_id().type_id,
    };
    let index = |i: usize| u16::try_from(i).map_err(|_| anyhow::anyhow!("--devices {n} is too many"));
    (0..n).map(|i| Ok(B::Device::from_id(DeviceId { type_id, index_id: index(i)? }))).collect()
}

// Unused in a build with every backend compiled in.
#[cfg_attr(all(feature = "ndarray", feature = "flex", feature = "wgpu"), allow(dead_code))]
fn not_compiled(choice: BackendChoice) -> anyhow::Error {
    let have: Vec<&str> = BackendChoice::compiled().into_iter().map(BackendChoice::name).collect();
    anyhow::anyhow!(
        "the {} backend was not compiled into this binary (it has: {}); rebuild with `cargo build --release --features {}`",
        choice.name(),
        have.join(", "),
        choice.name()
    )
}

/// Runs `job` on the chosen backend.
pub fn dispatch<J: BackendJob>(choice: BackendChoice, job: J) -> Result<J::Output> {
    match choice {
        BackendChoice::Ndarray => {
            #[cfg(feature = "ndarray")]
            {
                type B = burn::backend::Autodiff<burn::backend::NdArray<f32>>;
                job.run::<B>(Default::default(), "ndarray")
            }
            #[cfg(not(feature = "ndarray"))]
            {
                let _ = job;
                Err(not_compiled(choice))
            }
        }
        BackendChoice::Flex => {
            #[cfg(feature = "flex")]
            {
                type B = burn::backend::Autodiff<burn::backend::Flex>;
                job.run::<B>(Default::default(), "flex")
            }
            #[cfg(not(feature = "flex"))]
            {
                let _ = job;
                Err(not_compiled(choice))
            }
        }
        BackendChoice::Wgpu => {
            #[cfg(feature = "wgpu")]
            {
                type B = burn::backend::Autodiff<burn::backend::Wgpu>;
                let device = wgpu_device()?;
                job.run::<B>(device, "wgpu")
            }
            #[cfg(not(feature = "wgpu"))]
            {
                let _ = job;
                Err(not_compiled(choice))
            }
        }
    }
}

/// The default wgpu device (the highest-performance adapter wgpu finds: a discrete GPU before an
/// integrated one, a software driver such as lavapipe last), set up here so that the adapter it
/// chose is logged, then checked by running one small operation on it. burn panics when no
/// adapter exists, which is turned into an error here.
#[cfg(feature = "wgpu")]
fn wgpu_device() -> Result<burn::backend::wgpu::WgpuDevice> {
    use burn::backend::wgpu::{graphics::AutoGraphicsApi, init_setup, RuntimeOptions, WgpuDevice};
    use burn::tensor::Tensor;
    let device = WgpuDevice::default();
    let probe = device.clone();
    let ok = std::panic::catch_unwind(move || {
        let info = init_setup::<AutoGraphicsApi>(&probe, RuntimeOptions::default()).adapter.get_info();
        let t = Tensor::<burn::backend::Wgpu, 1>::ones([4], &probe);
        (info, t.sum().into_scalar())
    });
    match ok {
        Ok((info, _)) => {
            tracing::info!(
                adapter = %info.name,
                device_type = ?info.device_type,
                api = ?info.backend,
                driver = %info.driver_info,
                "wgpu adapter"
            );
            Ok(device)
        }
        Err(_) => anyhow::bail!(
            "the wgpu backend found no usable GPU adapter (install a Vulkan driver; on a CPU-only Linux machine `apt-get install mesa-vulkan-drivers` provides a software one)"
        ),
    }
}
