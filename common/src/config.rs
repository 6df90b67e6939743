//! Strict TOML config loading: unknown fields are errors (every config struct
//! derives `serde(deny_unknown_fields)`), and every error names the file.

use std::path::Path;

use serde::de::DeserializeOwned;

use crate::{Error, Result};

/// Config types check their values once, after parsing.
pub trait Validate {
    /// Returns the first invalid value, with what to do about it.
    fn validate(&self) -> Result<()>;
}

/// Parses `text` (from `path`, for messages) and validates it.
pub fn parse_toml<T: DeserializeOwned + Validate>(path: &Path, text: &str) -> Result<T> {
    let value: T =
        toml::from_str(text).map_err(|e| Error::ConfigParse { path: path.to_path_buf(), message: e.to_string() })?;
    value.validate()?;
    Ok(value)
}

/// Reads, parses and validates a TOML config file.
pub fn load_toml<T: DeserializeOwned + Validate>(path: &Path) -> Result<T> {
    let text =
        std::fs::read_to_string(path).map_err(|source| Error::ConfigRead { path: path.to_path_buf(), source })?;
    parse_toml(path, &text)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    #[serde(deny_unknown_fields)]
    struct Demo {
        /// Steps per rollout (thesis: 4096).
        n_steps: u32,
    }

    impl Validate for Demo {
        fn validate(&self) -> Result<()> {
            if self.n_steps == 0 {
                return Err(Error::ConfigValue { field: "n_steps", message: "must be at least 1".into() });
            }
            Ok(())
        }
    }

    #[test]
    fn unknown_fields_typos_and_bad_values_are_errors() {
        let p = Path::new("demo.toml");
        assert_eq!(parse_toml::<Demo>(p, "n_steps = 4096").expect("valid").n_steps, 4096);
        let err = parse_toml::<Demo>(p, "n_step = 4096").expect_err("typo");
        assert!(err.to_string().contains("demo.toml") && err.to_string().contains("n_step"), "{err}");
        let err = parse_toml::<Demo>(p, "n_steps = 0").expect_err("zero");
        assert!(err.to_string().contains("n_steps"), "{err}");
        let dir = tempfile::tempdir().expect("tempdir");
        let err = load_toml::<Demo>(&dir.path().join("missing.toml")).expect_err("missing");
        assert!(err.to_string().contains("missing.toml"), "{err}");
    }
}
