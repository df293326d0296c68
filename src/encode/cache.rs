//! A feature cache for frozen encoders, so training does not re-encode every crop every epoch.
//!
//! One safetensors file per encoder fingerprint and crop setting, keyed by `text:<task>` and
//! `image:<sequence id>`; written atomically, so an interrupted run keeps the previous cache.

use anyhow::Result;
use candle_core::Tensor;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

/// The `format` metadata of a cache file.
pub const CACHE_FORMAT: &str = "sight-feature-cache";

/// Cached features of one encoder configuration.
pub struct FeatureCache {
    path: PathBuf,
    key: String,
    entries: HashMap<String, Tensor>,
    dirty: bool,
}

impl FeatureCache {
    /// Opens (or starts) the cache at `path` for the configuration `key` (encoder fingerprints and
    /// crop settings). A file made for another key, or an unreadable one, is started afresh.
    pub fn open(path: &Path, key: &str) -> FeatureCache {
        let entries = match crate::util::load_tensors(path, CACHE_FORMAT) {
            Ok((t, meta)) if meta.get("key").map(String::as_str) == Some(key) => t,
            Ok(_) => {
                tracing::info!(
                    "feature cache {} was made for other encoders; rebuilding",
                    path.display()
                );
                HashMap::new()
            }
            Err(e) if path.exists() => {
                tracing::warn!("feature cache unusable, rebuilding: {e:#}");
                HashMap::new()
            }
            Err(_) => HashMap::new(),
        };
        FeatureCache {
            path: path.to_path_buf(),
            key: key.to_string(),
            entries,
            dirty: false,
        }
    }

    /// A cached feature.
    pub fn get(&self, key: &str) -> Option<&Tensor> {
        self.entries.get(key)
    }

    /// Stores a feature (kept in memory until [`FeatureCache::save`]).
    pub fn insert(&mut self, key: String, t: Tensor) {
        self.entries.insert(key, t);
        self.dirty = true;
    }

    /// Number of cached features.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether the cache is empty.
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Writes the cache if it changed.
    pub fn save(&mut self) -> Result<()> {
        if self.dirty {
            let meta = BTreeMap::from([
                ("format".to_string(), CACHE_FORMAT.to_string()),
                ("key".to_string(), self.key.clone()),
            ]);
            crate::util::save_tensors(&self.path, &self.entries, meta)?;
            self.dirty = false;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn cache_roundtrip_and_key_mismatch() {
        let p =
            std::env::temp_dir().join(format!("sight-cache-{}.safetensors", std::process::id()));
        let mut c = FeatureCache::open(&p, "enc-a");
        assert!(c.is_empty());
        c.insert(
            "image:x".into(),
            Tensor::new(&[1f32, 2.0], &Device::Cpu).unwrap(),
        );
        c.save().unwrap();
        let c2 = FeatureCache::open(&p, "enc-a");
        assert_eq!(
            c2.get("image:x").unwrap().to_vec1::<f32>().unwrap(),
            vec![1.0, 2.0]
        );
        assert!(
            FeatureCache::open(&p, "enc-b").is_empty(),
            "another encoder does not reuse the features"
        );
        std::fs::write(&p, b"garbage").unwrap();
        assert!(FeatureCache::open(&p, "enc-a").is_empty());
        std::fs::remove_file(&p).unwrap();
    }
}
