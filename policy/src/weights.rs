//! Weights as safetensors, loadable by PyTorch (`safetensors.torch.load`).
//!
//! Tensors are float32 under SB3's state-dict names. Each batch-norm layer
//! also gets PyTorch's `num_batches_tracked` (int64) so `load_state_dict`
//! works with `strict=True`; segdoom ignores it on load (tch keeps no such
//! counter; it only matters for `momentum=None`, which we never use). The file's
//! metadata carries the [`NetworkSpec`] as JSON under `segdoom.spec`.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Device, Kind, Tensor};

use crate::{Error, NetworkSpec, Policy, Result};

pub use segdoom_torchkit::fs::{temporary_path, write_atomic};

/// Metadata key of the network spec.
pub const SPEC_KEY: &str = "segdoom.spec";
const NUM_BATCHES: &str = "num_batches_tracked";

fn werr(e: impl std::fmt::Display) -> Error {
    Error::Weights(e.to_string())
}

/// Loads a safetensors state dict into `vs` by name (PyTorch's names, as tch
/// keeps them): every variable must be present with its shape and float32;
/// a tensor the store lacks is an error unless it is a `num_batches_tracked`
/// counter or starts with one of `ignore` (e.g. torchvision's
/// `aux_classifier.`).
pub fn load_var_store(vs: &tch::nn::VarStore, bytes: &[u8], ignore: &[&str]) -> Result<()> {
    let st = SafeTensors::deserialize(bytes).map_err(werr)?;
    let mut vars = vs.variables();
    for name in st.names() {
        let ignored = name.ends_with(NUM_BATCHES) || ignore.iter().any(|p| name.starts_with(p));
        if !vars.contains_key(name) && !ignored {
            return Err(Error::Weights(format!("unexpected tensor {name} for this network")));
        }
    }
    for (name, var) in vars.iter_mut() {
        let view = st.tensor(name).map_err(|_| Error::Weights(format!("missing tensor {name}")))?;
        let want: Vec<usize> = var.size().iter().map(|&d| d as usize).collect();
        if view.shape() != want.as_slice() || view.dtype() != Dtype::F32 {
            return Err(Error::Weights(format!(
                "{name}: {:?} {:?}, the network needs F32 {want:?}",
                view.dtype(),
                view.shape()
            )));
        }
        let src = Tensor::f_from_data_size(view.data(), &var.size(), Kind::Float)?.to_device(var.device());
        tch::no_grad(|| var.f_copy_(&src))?;
    }
    Ok(())
}

/// Saves every variable of `vs` as a float32 safetensors file (sorted by
/// name, with `num_batches_tracked` beside each batch norm so PyTorch's
/// strict `load_state_dict` accepts it) with `metadata`.
pub fn var_store_to_safetensors(vs: &tch::nn::VarStore, metadata: HashMap<String, String>) -> Result<Vec<u8>> {
    let mut named: Vec<(String, Dtype, Vec<usize>, Vec<u8>)> = Vec::new();
    for (name, t) in &vs.variables() {
        let t = t.to_device(Device::Cpu).to_kind(Kind::Float).contiguous();
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        let values = Vec::<f32>::try_from(t.flatten(0, -1)).map_err(werr)?;
        let bytes = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        named.push((name.clone(), Dtype::F32, shape, bytes));
        if let Some(prefix) = name.strip_suffix("running_mean") {
            named.push((format!("{prefix}{NUM_BATCHES}"), Dtype::I64, vec![], 0i64.to_le_bytes().to_vec()));
        }
    }
    named.sort_by(|a, b| a.0.cmp(&b.0));
    let views = named
        .iter()
        .map(|(n, d, s, b)| TensorView::new(*d, s.clone(), b).map(|v| (n.as_str(), v)))
        .collect::<std::result::Result<Vec<_>, _>>()
        .map_err(werr)?;
    let mut meta = metadata;
    meta.insert("format".to_string(), "pt".to_string());
    safetensors::serialize(views, Some(meta)).map_err(werr)
}

/// One metadata value of a safetensors file, if present.
pub fn safetensors_metadata(bytes: &[u8], key: &str) -> Result<Option<String>> {
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(werr)?;
    Ok(meta.metadata().as_ref().and_then(|m| m.get(key).cloned()))
}

impl Policy {
    /// The weights as safetensors bytes.
    pub fn to_safetensors(&self) -> Result<Vec<u8>> {
        let spec = serde_json::to_string(self.spec()).map_err(werr)?;
        var_store_to_safetensors(self.var_store(), HashMap::from([(SPEC_KEY.to_string(), spec)]))
    }

    /// Loads weights into this network: every variable must be present with its
    /// shape; anything else except `num_batches_tracked` is an error.
    pub fn load_safetensors(&mut self, bytes: &[u8]) -> Result<()> {
        load_var_store(self.var_store(), bytes, &[])?;
        self.refresh_low_precision()
    }

    /// The weights as the bus carries them: an encoded `PolicyWeights` of
    /// `run_id` at `version` of learner `epoch` (what the learner publishes,
    /// the actor applies).
    pub fn to_weights_message(&self, run_id: &str, version: u64, epoch: u64) -> Result<Vec<u8>> {
        use prost::Message;
        Ok(segdoom_proto::v1::PolicyWeights {
            run_id: run_id.to_string(),
            version,
            epoch,
            safetensors: self.to_safetensors()?.into(),
            spec: Some(self.spec().to_wire()),
        }
        .encode_to_vec())
    }

    /// The spec stored in a safetensors file's metadata.
    pub fn spec_of_safetensors(bytes: &[u8]) -> Result<NetworkSpec> {
        let json = safetensors_metadata(bytes, SPEC_KEY)?
            .ok_or_else(|| Error::Weights(format!("no {SPEC_KEY} metadata: not a segdoom policy file")))?;
        let spec: NetworkSpec = serde_json::from_str(&json).map_err(werr)?;
        spec.validate()?;
        Ok(spec)
    }

    /// Rebuilds a network from safetensors bytes (spec from the metadata).
    pub fn from_safetensors(bytes: &[u8], device: Device) -> Result<Self> {
        let mut p = Policy::new(Self::spec_of_safetensors(bytes)?, device, 0)?;
        p.load_safetensors(bytes)?;
        Ok(p)
    }

    /// Writes a `.safetensors` file (through a temporary file and a rename, so
    /// a crash never leaves half a file).
    pub fn save(&self, path: &Path) -> Result<()> {
        let bytes = self.to_safetensors()?;
        write_atomic(path, &bytes).map_err(|source| Error::Io { path: path.to_path_buf(), source })
    }

    /// Reads a `.safetensors` file written by [`Policy::save`].
    pub fn load(path: &Path, device: Device) -> Result<Self> {
        let bytes = std::fs::read(path).map_err(|source| Error::Io { path: path.to_path_buf(), source })?;
        Self::from_safetensors(&bytes, device)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Representation;

    #[test]
    fn bytes_round_trip_and_mismatches() {
        let spec = NetworkSpec::thesis(Representation::Ss, 1).with_frame(40, 48);
        let a = Policy::new(spec.clone(), Device::Cpu, 1).expect("build");
        let bytes = a.to_safetensors().expect("save");
        let b = Policy::from_safetensors(&bytes, Device::Cpu).expect("load");
        let x = Tensor::rand([2, 1, 40, 48], (Kind::Float, Device::Cpu));
        assert!(a.forward_t(&x, false).logits.allclose(&b.forward_t(&x, false).logits, 0., 0., false));
        // Other seed, other weights, until loaded.
        let mut c = Policy::new(spec, Device::Cpu, 2).expect("build");
        assert!(!a.forward_t(&x, false).logits.allclose(&c.forward_t(&x, false).logits, 1e-7, 1e-7, false));
        c.load_safetensors(&bytes).expect("load");
        assert!(a.forward_t(&x, false).logits.allclose(&c.forward_t(&x, false).logits, 0., 0., false));
        // A network of another shape refuses the weights with a message.
        let mut d =
            Policy::new(NetworkSpec::thesis(Representation::Rgb, 1).with_frame(40, 48), Device::Cpu, 0).expect("build");
        let err = d.load_safetensors(&bytes).expect_err("channel mismatch");
        assert!(err.to_string().contains("features_extractor.cnn.0.weight"), "{err}");
        assert!(Policy::from_safetensors(b"not safetensors", Device::Cpu).is_err());
        assert!(Policy::from_safetensors(&bytes[..bytes.len() / 2], Device::Cpu).is_err());
    }

    #[test]
    fn file_round_trip() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("policy.safetensors");
        let a = Policy::new(NetworkSpec::mlp(4, 2), Device::Cpu, 3).expect("build");
        a.save(&path).expect("save");
        let b = Policy::load(&path, Device::Cpu).expect("load");
        assert_eq!(b.spec(), a.spec());
        assert!(Policy::load(&dir.path().join("missing.safetensors"), Device::Cpu).is_err());
    }
}
