//! Segmentation datasets from episode logs: every `CaptureFrame` that holds
//! both the RGB frame and the ground-truth mask (what `segdoom recorder`
//! writes, or `segdoom replay dataset` extracts). Frames stay encoded (LZ4
//! RGB, planar or interleaved; segv1 masks: ~30 KB instead of ~110 KB a
//! frame) until a batch needs them.

use std::path::PathBuf;

use segdoom_common::classes::NUM_CLASSES;
use segdoom_proto::v1::{CaptureFrame, EncodedFrame};
use tch::{Kind, Tensor};

use crate::{Error, Result};

/// One frame with its mask.
#[derive(Debug, Clone)]
pub struct Sample {
    /// RGB, `H x W x 3` (any image codec: actors capture png).
    pub rgb: EncodedFrame,
    /// The ground-truth mask, `H x W`.
    pub ss: EncodedFrame,
    /// Which episode: actor, env, episode number.
    pub episode: (String, u32, u64),
    /// Step within the episode.
    pub step: u32,
}

/// The frames of one or more episode logs, in episode and step order.
#[derive(Debug)]
pub struct Dataset {
    samples: Vec<Sample>,
    /// Frame rows.
    pub height: u32,
    /// Frame columns.
    pub width: u32,
}

/// The `.mcap` files of `paths` (a directory means every `.mcap` in it, sorted).
pub fn mcap_files(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut inside: Vec<PathBuf> = std::fs::read_dir(p)
                .map_err(|e| Error::Io(format!("{}: {e}", p.display())))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|f| f.extension().is_some_and(|x| x == "mcap"))
                .collect();
            inside.sort();
            if inside.is_empty() {
                return Err(Error::Data(format!("{} holds no .mcap files", p.display())));
            }
            out.extend(inside);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

impl Dataset {
    /// Reads every frame with RGB and a mask from `paths` (files or directories).
    pub fn open(paths: &[PathBuf]) -> Result<Self> {
        let files = mcap_files(paths)?;
        let mut samples = Vec::new();
        let mut skipped = 0usize;
        for f in &files {
            let log = segdoom_eplog::read::LogFile::open(f).map_err(|e| Error::Data(e.to_string()))?;
            for m in log.of_type("segdoom.v1.CaptureFrame") {
                let frame: CaptureFrame = m.decode().map_err(|e| Error::Data(format!("{}: {e}", f.display())))?;
                match (frame.rgb, frame.ss) {
                    (Some(rgb), Some(ss)) if usable(&rgb, &ss) => {
                        samples.push(Sample {
                            rgb,
                            ss,
                            episode: (frame.actor_id, frame.env_index, frame.episode),
                            step: frame.step,
                        });
                    }
                    _ => skipped += 1,
                }
            }
        }
        if skipped > 0 {
            tracing::warn!(skipped, "capture frames without both an RGB frame and a mask were left out");
        }
        Self::from_samples(samples).map_err(|e| match e {
            Error::Data(m) => Error::Data(format!("{m} (in {})", show(&files))),
            other => other,
        })
    }

    /// A dataset of `samples` (sorted into episode and step order); frames
    /// that are not an RGB image with a mask of its size and the 13 classes
    /// are an error.
    pub fn from_samples(mut samples: Vec<Sample>) -> Result<Self> {
        if let Some(bad) = samples.iter().position(|s| !usable(&s.rgb, &s.ss)) {
            return Err(Error::Data(format!(
                "frame {bad} is not an RGB image with a mask of its size and at most {NUM_CLASSES} classes"
            )));
        }
        let Some(first) = samples.first() else {
            return Err(Error::Data(
                "no capture frame holds both RGB and the ground-truth mask: record with `segdoom recorder \
                 --images all` while an actor captures, or extract one with `segdoom replay dataset`"
                    .into(),
            ));
        };
        let (height, width) = (first.rgb.height, first.rgb.width);
        if let Some(odd) = samples.iter().find(|s| (s.rgb.height, s.rgb.width) != (height, width)) {
            return Err(Error::Data(format!(
                "frames of two sizes ({width}x{height} and {}x{}): use recordings of one resolution",
                odd.rgb.width, odd.rgb.height
            )));
        }
        samples.sort_by(|a, b| (&a.episode, a.step).cmp(&(&b.episode, b.step)));
        Ok(Self { samples, height, width })
    }

    /// Frames.
    pub fn len(&self) -> usize {
        self.samples.len()
    }

    /// No frames (never, for an opened dataset).
    pub fn is_empty(&self) -> bool {
        self.samples.is_empty()
    }

    /// Bytes the encoded frames hold.
    pub fn encoded_bytes(&self) -> usize {
        self.samples.iter().map(|s| s.rgb.data.len() + s.ss.data.len()).sum()
    }

    /// Episodes.
    pub fn episodes(&self) -> usize {
        let mut n = 0;
        let mut last = None;
        for s in &self.samples {
            if last != Some(&s.episode) {
                n += 1;
                last = Some(&s.episode);
            }
        }
        n
    }

    /// The 90/10 split (for `val_fraction` 0.1) as frame indices (train,
    /// held out). Frames a step apart are near copies, so the split takes
    /// blocks of [`SPLIT_BLOCK`] consecutive frames, never single frames: a
    /// held-out frame's neighbours are mostly held out too. Deterministic in
    /// `seed`.
    pub fn split(&self, val_fraction: f64, seed: u64) -> (Vec<usize>, Vec<usize>) {
        let blocks = self.samples.len().div_ceil(SPLIT_BLOCK);
        let mut order: Vec<usize> = (0..blocks).collect();
        shuffle(&mut order, seed);
        let held = if val_fraction <= 0.0 || blocks < 2 {
            0
        } else {
            ((blocks as f64 * val_fraction).round() as usize).clamp(1, blocks - 1)
        };
        let mut is_val = vec![false; blocks];
        for &b in &order[..held] {
            is_val[b] = true;
        }
        (0..self.samples.len()).partition(|&i| !is_val[i / SPLIT_BLOCK])
    }

    /// RGB `[N, H, W, 3]` and masks `[N, H, W]` (uint8) of the frames at `indices`.
    pub fn batch(&self, indices: &[usize]) -> Result<(Tensor, Tensor)> {
        let (h, w) = (self.height as usize, self.width as usize);
        let mut rgb = Vec::with_capacity(indices.len() * h * w * 3);
        let mut ss = Vec::with_capacity(indices.len() * h * w);
        for &i in indices {
            let s = self.samples.get(i).ok_or_else(|| Error::Data(format!("no frame {i}")))?;
            let decode =
                |f: &EncodedFrame| segdoom_eplog::write::decode_frame(f).map_err(|e| Error::Data(e.to_string()));
            rgb.extend_from_slice(&decode(&s.rgb)?);
            ss.extend_from_slice(&decode(&s.ss)?);
        }
        let n = indices.len() as i64;
        let (h, w) = (h as i64, w as i64);
        Ok((
            Tensor::from_slice(&rgb).view([n, h, w, 3]).to_kind(Kind::Uint8),
            Tensor::from_slice(&ss).view([n, h, w]).to_kind(Kind::Uint8),
        ))
    }
}

/// An RGB frame with a mask of the same size over at most the 13 classes,
/// big enough to segment (ids past the table would crash the loss).
fn usable(rgb: &EncodedFrame, ss: &EncodedFrame) -> bool {
    rgb.channels == 3
        && ss.channels == 1
        && (rgb.height, rgb.width) == (ss.height, ss.width)
        && rgb.height >= crate::serve::MIN_SIDE
        && rgb.width >= crate::serve::MIN_SIDE
        && (1..=NUM_CLASSES as u32).contains(&ss.num_classes)
}

/// Consecutive frames that go to the same side of the split.
pub const SPLIT_BLOCK: usize = 50;

fn show(files: &[PathBuf]) -> String {
    let names: Vec<String> = files.iter().take(3).map(|f| f.display().to_string()).collect();
    let more = if files.len() > 3 { format!(" and {} more", files.len() - 3) } else { String::new() };
    format!("{}{more}", names.join(", "))
}

/// Shuffles `items` in place with the learner's seeded permutation (so one
/// Fisher-Yates serves both).
pub fn shuffle<T: Clone>(items: &mut Vec<T>, seed: u64) {
    let order = segdoom_torchkit::rng::permutation(items.len(), &mut segdoom_policy::SplitMix64(seed));
    *items = order.into_iter().map(|k| items[k].clone()).collect();
}

#[cfg(test)]
mod tests {
    use super::*;
    use segdoom_codec::{ImageCodec, MaskCodec, MaskShape, encode_image, encode_mask};

    fn sample(episode: u64, step: u32, value: u8) -> Sample {
        let (h, w) = (18u32, 16u32);
        let rgb = vec![value; (h * w * 3) as usize];
        let mask = vec![value % 13; (h * w) as usize];
        Sample {
            rgb: encode_image(ImageCodec::Lz4, &rgb, h, w, 3).unwrap(),
            ss: encode_mask(MaskCodec::DEFAULT, &mask, MaskShape::new(h, w), 13).unwrap(),
            episode: ("a".into(), 0, episode),
            step,
        }
    }

    #[test]
    fn split_is_blockwise_deterministic_and_disjoint() {
        let samples: Vec<Sample> = (0..500).map(|i| sample(i / 100, (i % 100) as u32, i as u8)).collect();
        let d = Dataset::from_samples(samples).unwrap();
        assert_eq!(d.episodes(), 5);
        let (train, val) = d.split(0.1, 7);
        assert_eq!(train.len() + val.len(), 500);
        assert_eq!(val.len(), SPLIT_BLOCK, "10 blocks of 50, one held out");
        assert!(val.windows(2).all(|p| p[1] == p[0] + 1), "one contiguous block");
        assert_eq!(d.split(0.1, 7), (train.clone(), val.clone()), "deterministic");
        assert_ne!(d.split(0.1, 8).1, val, "another seed, another block");
        let (all, none) = d.split(0.0, 7);
        assert_eq!((all.len(), none.len()), (500, 0));
    }

    #[test]
    fn batches_decode_and_bad_sets_are_errors() {
        let d = Dataset::from_samples(vec![sample(0, 1, 5), sample(0, 0, 3)]).unwrap();
        let (rgb, ss) = d.batch(&[0, 1]).unwrap();
        assert_eq!(rgb.size(), [2, 18, 16, 3]);
        assert_eq!(ss.size(), [2, 18, 16]);
        // Sorted by step: frame 0 is the step-0 one (value 3).
        assert_eq!(i64::try_from(ss.get(0).get(0).get(0)).unwrap(), 3);
        assert_eq!(i64::try_from(rgb.get(1).get(17).get(15).get(2)).unwrap(), 5);
        assert!(d.batch(&[2]).is_err());
        assert!(Dataset::from_samples(Vec::new()).unwrap_err().to_string().contains("segdoom replay dataset"));
        let mut odd = sample(0, 2, 1);
        odd.rgb = encode_image(ImageCodec::Lz4, &[0; 20 * 20 * 3], 20, 20, 3).unwrap();
        odd.ss = encode_mask(MaskCodec::DEFAULT, &[0; 20 * 20], MaskShape::new(20, 20), 13).unwrap();
        assert!(Dataset::from_samples(vec![sample(0, 1, 5), odd]).unwrap_err().to_string().contains("two sizes"));
        // A mask that is not the frame's size, or declares more classes, is refused.
        let mut mismatched = sample(0, 3, 1);
        mismatched.ss = encode_mask(MaskCodec::DEFAULT, &[0; 20 * 20], MaskShape::new(20, 20), 13).unwrap();
        assert!(Dataset::from_samples(vec![mismatched]).is_err());
        let mut many = sample(0, 4, 1);
        many.ss.num_classes = 40;
        assert!(Dataset::from_samples(vec![many]).is_err());
    }
}
