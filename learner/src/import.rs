//! Stable-Baselines3 PPO agents with the thesis network (DESIGN.md section
//! 5, "Network": the thesis CNN as SB3 features extractor, two Tanh layers
//! per head) as segdoom policies and checkpoints: what `segdoom import sb3`
//! reads and writes, so the thesis' published agents are scored next to
//! segdoom's own. The run directory around the checkpoint (its run config)
//! is segdoom-cluster's `import`.
//!
//! SB3's `model.save()` writes a zip holding `policy.pth` (the policy's
//! state dict, written by `torch.save`) and `data` (JSON; the spaces and
//! anything unserialisable as base64 cloudpickle). The embedded
//! interpreter's torch reads `policy.pth` with `weights_only=True`, whose
//! unpickler builds tensors and plain containers only, so no code stored
//! in the file runs; `data`'s pickles are never loaded. segdoom's parameter
//! names are SB3's own (segdoom_policy's lib docs), so the import is a
//! check and a copy: the network spec is inferred from the tensors' shapes
//! (and the observation space's readable shape), the network built, and
//! every one of its tensors must be present with its shape; anything else
//! in the file is an error naming it.

use std::collections::HashMap;
use std::path::Path;

use pyo3::prelude::*;
use pyo3::types::{PyBytes, PyModule};
use segdoom_policy::{NetworkSpec, Policy, Representation};
use segdoom_torchkit::adam::Adam;
use tch::{Device, Kind, Tensor};

use crate::checkpoint::{self, State};

/// Errors of reading an SB3 agent and writing its checkpoint.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Not an agent segdoom can import, said as what is wrong.
    #[error("{0}")]
    Refused(String),
    /// What was being done (the model read, a file written) when `source`
    /// failed.
    #[error("{what}")]
    Context {
        /// What was being done.
        what: String,
        /// Why it failed.
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    /// The network could not be built.
    #[error(transparent)]
    Policy(#[from] segdoom_policy::Error),
    /// libtorch failed.
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    /// The checkpoint could not be written.
    #[error(transparent)]
    Checkpoint(#[from] crate::Error),
}

/// Result alias for this module.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Returns [`Error::Refused`] with a formatted message.
macro_rules! refuse {
    ($($arg:tt)*) => {
        return Err(Error::Refused(format!($($arg)*)))
    };
}

/// `map_err` into [`Error::Context`].
fn context<E: std::error::Error + Send + Sync + 'static>(what: impl FnOnce() -> String) -> impl FnOnce(E) -> Error {
    move |source| Error::Context { what: what(), source: Box::new(source) }
}

/// An SB3 agent read from its zip: the network with SB3's weights and
/// SB3's counters.
#[derive(Debug)]
pub struct Sb3Agent {
    /// The thesis network the tensors are (its spec inferred from their
    /// shapes), every variable SB3's.
    pub policy: Policy,
    /// `_stable_baselines3_version`, if the zip has it.
    pub version: Option<String>,
    /// SB3's `num_timesteps` (0 if the zip does not say).
    pub steps: u64,
    /// SB3's `_n_updates` (0 if the zip does not say).
    pub updates: u64,
    /// Tensors of SB3's extra copies of the shared extractor
    /// (`pi_features_extractor.`, `vf_features_extractor.`), checked equal
    /// to the extractor's.
    pub shared: usize,
}

/// A tensor of `policy.pth`: name, torch dtype, shape, float32 values
/// (little-endian bytes; empty for tensors that are not floating point).
type Entry = (String, String, Vec<i64>, Vec<u8>);

/// What the embedded Python reads out of the zip.
struct Archive {
    /// `data`, parsed, if the zip has it.
    data: Option<serde_json::Value>,
    /// `_stable_baselines3_version`.
    version: Option<String>,
    /// `policy.pth`'s tensors in its order.
    tensors: Vec<Entry>,
}

const READ_ZIP: &str = r#"
import io, zipfile

def read(path):
    """(None, (data, version, tensors)), or (what is wrong, None)."""
    try:
        return None, _read(path)
    except ValueError as e:
        return str(e), None

def _read(path):
    try:
        archive = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as e:
        raise ValueError(f"not a zip archive ({e}): an SB3 model is the .zip that model.save() writes") from None
    with archive:
        names = archive.namelist()
        if "policy.pth" not in names:
            raise ValueError(
                f"no policy.pth in the archive (it holds {sorted(names)[:8]}): not a Stable-Baselines3 model .zip")
        text = lambda n: archive.read(n).decode("utf-8", "replace") if n in names else None
        data, version = text("data"), text("_stable_baselines3_version")
        raw = archive.read("policy.pth")
    import torch
    try:
        # weights_only: the restricted unpickler, tensors and containers only.
        state = torch.load(io.BytesIO(raw), map_location="cpu", weights_only=True)
    except Exception as e:
        why = str(e)
        # torch's own advice (load with weights_only=False) is what must not be done here.
        if "WeightsUnpickler error:" in why:
            why = why.split("WeightsUnpickler error:", 1)[1].split(". Please", 1)[0]
        why = " ".join(why.split())[:300]
        raise ValueError(
            "policy.pth is not a plain state dict of tensors (torch.load with weights_only=True refused it, "
            f"so nothing in it ran): {type(e).__name__}: {why}") from None
    if not isinstance(state, dict):
        raise ValueError(f"policy.pth holds a {type(state).__name__}, not a state dict")
    tensors = []
    for name, t in state.items():
        if not isinstance(name, str) or not isinstance(t, torch.Tensor):
            raise ValueError(f"policy.pth: entry {name!r} is a {type(t).__name__}, not a named tensor")
        dtype = str(t.dtype).removeprefix("torch.")
        t = t.detach().cpu()
        values = t.to(torch.float32).contiguous().numpy().tobytes() if t.is_floating_point() else b""
        tensors.append((name, dtype, list(t.shape), values))
    return data, version, tensors
"#;

type Raw = (Option<String>, Option<String>, Vec<Entry>);

fn read_archive(path: &Path) -> Result<Archive> {
    if !path.is_file() {
        refuse!("{} is not a file: give the .zip that SB3's model.save() wrote", path.display());
    }
    let read = segdoom_pyhost::with_python_serialized(|py| -> PyResult<std::result::Result<Raw, String>> {
        let code = std::ffi::CString::new(READ_ZIP)?;
        let m = PyModule::from_code(py, &code, c"segdoom_import_sb3.py", c"segdoom_import_sb3")?;
        let (error, found) = m
            .getattr("read")?
            .call1((path.to_string_lossy().as_ref(),))?
            .extract::<(Option<String>, Option<(Option<String>, Option<String>, Vec<Bound<'_, PyAny>>)>)>()?;
        let Some((data, version, items)) = found else {
            return Ok(Err(error.unwrap_or_default()));
        };
        let mut tensors = Vec::with_capacity(items.len());
        for item in items {
            // The values as one bytes object, copied once (not element by element).
            let (name, dtype, shape, values): (String, String, Vec<i64>, Bound<'_, PyBytes>) = item.extract()?;
            tensors.push((name, dtype, shape, values.as_bytes().to_vec()));
        }
        Ok(Ok((data, version, tensors)))
    })
    .map_err(context(|| format!("cannot import {}: the embedded Python failed", path.display())))?;
    let (data, version, tensors) =
        read.map_err(|why| Error::Refused(format!("cannot import {}: {why}", path.display())))?;
    // SB3's `data` is for SB3; without it the shapes still say enough.
    let data = data.and_then(|d| serde_json::from_str(&d).ok());
    Ok(Archive { data, version: version.map(|v| v.trim().to_string()), tensors })
}

/// An integer of SB3's `data`, stored as a number or (numpy integers) as
/// its text.
fn json_int(v: &serde_json::Value) -> Option<u64> {
    v.as_u64().or_else(|| v.as_str().and_then(|s| s.trim().parse().ok()))
}

/// The observation shape `[C, H, W]` that SB3 wrote readably beside the
/// pickled space.
fn observation_shape(data: Option<&serde_json::Value>) -> Option<[u32; 3]> {
    let shape = data?.get("observation_space")?.get("_shape")?.as_array()?;
    let dims: Vec<u32> = shape.iter().filter_map(|d| json_int(d).and_then(|n| u32::try_from(n).ok())).collect();
    <[u32; 3]>::try_from(dims.as_slice()).ok().filter(|_| shape.len() == 3)
}

/// The thesis frame (DESIGN.md section 5: 256x144, 25,088 features after
/// the convolutions), assumed when the zip does not say its frame.
const THESIS_FRAME: (u32, u32) = (144, 256);
const THESIS_FLAT: i64 = 25_088;

/// The spec of the thesis network these tensors are, from their shapes.
/// `representation` is `--representation`: `None` infers it.
fn infer_spec(
    shapes: &HashMap<&str, &[i64]>,
    data: Option<&serde_json::Value>,
    representation: Option<Representation>,
) -> Result<NetworkSpec> {
    fn shape<'a>(shapes: &HashMap<&str, &'a [i64]>, name: &str, rank: usize) -> Result<&'a [i64]> {
        match shapes.get(name) {
            Some(s) if s.len() == rank => Ok(s),
            Some(s) => refuse!("{name} has shape {s:?}; the thesis network's has {rank} dimensions"),
            None => refuse!("no {name}{}", what_it_is(shapes)),
        }
    }
    let conv = shape(shapes, "features_extractor.cnn.0.weight", 4)?;
    if conv[2..] != [5, 5] {
        refuse!(
            "the first convolution has {}x{} kernels, the thesis CNN 5x5 (k5 s4, k4 s2, k3 s1, each with batch norm){}",
            conv[2],
            conv[3],
            if conv[2..] == [8, 8] { ": this is SB3's default NatureCNN" } else { "" }
        );
    }
    let channels = u32::try_from(conv[1]).map_err(context(|| "negative channels".into()))?;
    let linear = shape(shapes, "features_extractor.linear.0.weight", 2)?;
    let head = shape(shapes, "mlp_extractor.policy_net.0.weight", 2)?;
    let actions = shape(shapes, "action_net.weight", 2)?;
    let (features, flat, head_width, num_actions) = (linear[0], linear[1], head[0], actions[0]);
    let representation = match (representation, channels) {
        (Some(Representation::Rgb), 3) | (None, 3) => Representation::Rgb,
        (Some(Representation::Ss), 1) | (None, 1) => Representation::Ss,
        (Some(Representation::RgbSs), 4) => Representation::RgbSs,
        // The thesis' SS(4) agent alone has 128-wide heads.
        (None, 4) if head_width == 128 => Representation::SsStack,
        (None, 4) => Representation::RgbSs,
        (Some(Representation::SsStack), _) | (None, _) => Representation::SsStack,
        (Some(Representation::Vector), _) => {
            refuse!("a vector representation has no convolution: segdoom imports the thesis CNN policies")
        }
        (Some(r), c) => {
            let (name, takes) = match r {
                Representation::Rgb => ("rgb", 3),
                Representation::Ss => ("ss", 1),
                _ => ("rgb-ss", 4),
            };
            refuse!("--representation {name} takes {takes} input channels; this network's first convolution takes {c}")
        }
    };
    let (height, width) = match observation_shape(data) {
        Some([c, h, w]) if c == channels => (h, w),
        Some(s) => refuse!(
            "the zip's observation space is {s:?} (channels first), its first convolution takes {channels} channels: \
             only channels-first image observations are supported"
        ),
        None if flat == THESIS_FLAT => THESIS_FRAME,
        None => refuse!(
            "the zip's data does not say the frame size, and the feature layer's {flat} inputs are not the thesis \
             256x144 frame's {THESIS_FLAT}"
        ),
    };
    let int = |v: i64, what: &str| u32::try_from(v).map_err(context(|| format!("{what} {v}")));
    let spec = NetworkSpec {
        representation,
        height,
        width,
        stack: if representation == Representation::SsStack { channels } else { 1 },
        num_actions: int(num_actions, "actions")?,
        head_width: int(head_width, "head width")?,
        features: int(features, "features")?,
        obs_dim: 0,
        lstm_hidden: 0,
    };
    spec.validate()?;
    if let Some(n) = data.and_then(|d| d.get("action_space")).and_then(|a| a.get("n")).and_then(json_int)
        && n != u64::from(spec.num_actions)
    {
        refuse!("the zip's action space has {n} actions, its action head {}", spec.num_actions);
    }
    Ok(spec)
}

/// Checks what the weights' shapes cannot show: SB3 computed the network
/// on observations divided by 255 (uint8 images with `normalize_images`, as
/// the thesis trained, and as segdoom feeds its input: DESIGN.md section 5)
/// and its heads with Tanh. SB3 writes these readably beside their pickles.
fn check_inputs_and_activation(data: Option<&serde_json::Value>) -> Result<()> {
    let Some(data) = data else { return Ok(()) };
    let kwargs = data.get("policy_kwargs");
    if kwargs.and_then(|k| k.get("normalize_images")).and_then(serde_json::Value::as_bool) == Some(false) {
        refuse!(
            "the agent was trained with normalize_images=False (on inputs 0-255); segdoom feeds the thesis network \
             inputs divided by 255, so it would not play as trained"
        );
    }
    if let Some(dtype) = data.get("observation_space").and_then(|o| o.get("dtype")).and_then(|d| d.as_str())
        && dtype != "uint8"
    {
        refuse!(
            "the observation space is {dtype}: SB3 divides only uint8 images by 255, and segdoom's input is the \
             thesis' uint8 frames divided by 255"
        );
    }
    if let Some(act) = kwargs.and_then(|k| k.get("activation_fn")).and_then(|a| a.as_str())
        && !act.contains("Tanh")
    {
        refuse!("the heads use {act}; the thesis network's (and segdoom's) use Tanh");
    }
    Ok(())
}

/// A hint at what a file without the thesis extractor holds.
fn what_it_is(shapes: &HashMap<&str, &[i64]>) -> String {
    let has = |p: &str| shapes.keys().any(|k| k.starts_with(p));
    if has("q_net") || has("actor.") || has("critic") {
        ": not a PPO policy (segdoom imports SB3 PPO agents)".into()
    } else if has("lstm") {
        ": a recurrent policy (sb3-contrib RecurrentPPO), which segdoom's network has no LSTM for".into()
    } else if has("mlp_extractor") && !has("features_extractor.cnn") {
        ": an MlpPolicy (vector observations); segdoom imports the thesis CNN policies".into()
    } else {
        ": not the thesis network (features_extractor.cnn / .linear, mlp_extractor, action_net, value_net)".into()
    }
}

/// `policy` with every variable copied from `tensors` (SB3's names are
/// segdoom's); any tensor left over is an error. Returns how many tensors
/// of the shared extractor's extra copies were checked.
fn fill(policy: &Policy, archive: &Archive) -> Result<usize> {
    let by_name: HashMap<&str, &Entry> = archive.tensors.iter().map(|t| (t.0.as_str(), t)).collect();
    let vars = policy.var_store().variables();
    let values = |name: &str| -> Result<Tensor> {
        let Some((_, dtype, shape, bytes)) = by_name.get(name) else { refuse!("no {name} in policy.pth") };
        if bytes.len() != shape.iter().product::<i64>().max(0) as usize * 4 {
            refuse!("{name} is {dtype}, not a floating-point tensor");
        }
        Ok(Tensor::f_from_data_size(bytes, shape, Kind::Float)?)
    };
    for (name, var) in &vars {
        let src = values(name)?;
        if src.size() != var.size() {
            refuse!(
                "{name} has shape {:?}; the inferred network ({:?}) needs {:?}",
                src.size(),
                policy.spec(),
                var.size()
            );
        }
        tch::no_grad(|| var.shallow_clone().f_copy_(&src))?;
    }
    let mut shared = 0;
    for (name, dtype, _, _) in &archive.tensors {
        if vars.contains_key(name) || name.ends_with("num_batches_tracked") {
            continue;
        }
        // SB3 lists a shared extractor three times; separate ones differ.
        let alias = ["pi_features_extractor.", "vf_features_extractor."]
            .iter()
            .find_map(|p| name.strip_prefix(p))
            .map(|rest| format!("features_extractor.{rest}"));
        match alias {
            Some(own) if vars.contains_key(&own) => {
                if !values(name)?.equal(&values(&own)?) {
                    refuse!(
                        "{name} differs from {own}: the policy and value heads have separate feature extractors \
                         (share_features_extractor=False), and segdoom's network shares one"
                    );
                }
                shared += 1;
            }
            _ => refuse!("unexpected tensor {name} ({dtype}) for the thesis network {:?}", policy.spec()),
        }
    }
    Ok(shared)
}

/// Reads the SB3 PPO agent `model` (the `.zip` that `PPO.save()` writes)
/// as the thesis network on the CPU; `representation` is the one the agent
/// was trained on (`None`: from the first convolution's channels: 1 ss,
/// 3 rgb, 4 rgb-ss with 64-wide heads or ss-stack (SS(4)) with 128-wide
/// ones, as the thesis built them). Errors say why the file is not an agent
/// segdoom can import.
pub fn read(model: &Path, representation: Option<Representation>) -> Result<Sb3Agent> {
    let archive = read_archive(model)?;
    let refused = |e: Error| Error::Context {
        what: format!("{}: not an agent segdoom can import", model.display()),
        source: Box::new(e),
    };
    let shapes: HashMap<&str, &[i64]> = archive.tensors.iter().map(|t| (t.0.as_str(), t.2.as_slice())).collect();
    let spec = infer_spec(&shapes, archive.data.as_ref(), representation).map_err(refused)?;
    check_inputs_and_activation(archive.data.as_ref()).map_err(refused)?;
    let policy = Policy::new(spec, Device::Cpu, 0)?;
    let shared = fill(&policy, &archive).map_err(refused)?;
    if !policy.is_finite() {
        refuse!("{}: the weights hold NaN or infinite values (a diverged run?)", model.display());
    }
    let data = archive.data.as_ref();
    let int = |key: &str| data.and_then(|d| d.get(key)).and_then(json_int).unwrap_or(0);
    Ok(Sb3Agent { policy, version: archive.version, steps: int("num_timesteps"), updates: int("_n_updates"), shared })
}

impl Sb3Agent {
    /// Writes the agent as `run`'s checkpoint: policy version 1, SB3's
    /// steps and updates, `config` (TOML) as its run config, and a fresh
    /// Adam at `learning_rate`. `force` first removes every checkpoint
    /// already there (all of `checkpoint/`, `checkpoint.new/` and
    /// `checkpoint.prev/`).
    pub fn save(&self, run: &Path, config: String, learning_rate: f64, force: bool) -> Result<()> {
        let state = State { version: 1, steps: self.steps, updates: self.updates, config, ..State::default() };
        if force {
            // Whole: `checkpoint::load` takes the complete checkpoint with the
            // most updates among the three places, which could be the old run's.
            for place in ["checkpoint", "checkpoint.new", "checkpoint.prev"].map(|d| run.join(d)) {
                if place.exists() {
                    std::fs::remove_dir_all(&place)
                        .map_err(context(|| format!("cannot remove {}", place.display())))?;
                }
            }
        }
        checkpoint::save(run, &self.policy, &Adam::new(learning_rate), &state)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
