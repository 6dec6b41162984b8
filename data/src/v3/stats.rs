//! `meta/stats.json`: per feature min, max, mean, std, count and the
//! quantiles q01…q99. Vectors have one value per entry; images one per
//! channel (shape [3, 1, 1], pixels scaled to [0, 1]), from sampled frames.
//! Episodes combine exactly for count/min/max/mean/std and count-weighted
//! for quantiles, as LeRobot aggregates them.

use std::collections::BTreeMap;

use foresight_runtime::stats::interpolated_quantile;
use serde_json::{json, Map, Value};

use crate::DataError;

const QUANTILES: [(&str, f64); 5] = [("q01", 0.01), ("q10", 0.10), ("q50", 0.50), ("q90", 0.90), ("q99", 0.99)];

#[derive(Debug, Clone, PartialEq)]
pub struct FeatureStats {
    pub image: bool,
    pub count: u64,
    pub min: Vec<f64>,
    pub max: Vec<f64>,
    pub mean: Vec<f64>,
    pub std: Vec<f64>,
    /// In the order of `QUANTILES`.
    pub quantiles: [Vec<f64>; 5],
}

impl FeatureStats {
    /// Stats of `columns[j]` = every value of entry j.
    pub fn of_columns(columns: Vec<Vec<f64>>, count: u64, image: bool) -> Self {
        let mut s = FeatureStats {
            image,
            count,
            min: vec![],
            max: vec![],
            mean: vec![],
            std: vec![],
            quantiles: Default::default(),
        };
        for mut col in columns {
            col.sort_by(f64::total_cmp);
            let n = col.len().max(1) as f64;
            let mean = col.iter().sum::<f64>() / n;
            let var = col.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
            s.min.push(col.first().copied().unwrap_or(0.0));
            s.max.push(col.last().copied().unwrap_or(0.0));
            s.mean.push(mean);
            s.std.push(var.sqrt());
            for (k, (_, q)) in QUANTILES.iter().enumerate() {
                s.quantiles[k].push(interpolated_quantile(&col, *q));
            }
        }
        s
    }

    /// Row-major `values` of `dim` entries per row.
    pub fn of_vectors(values: &[f32], dim: usize) -> Self {
        let rows = values.len().checked_div(dim).unwrap_or(0);
        let columns = (0..dim).map(|j| (0..rows).map(|r| values[r * dim + j] as f64).collect()).collect();
        Self::of_columns(columns, rows as u64, false)
    }

    /// Sampled RGB frames: every `stride`-th pixel, per channel, in [0, 1].
    pub fn of_images(frames: &[Vec<u8>], stride: usize) -> Self {
        let mut columns = vec![Vec::new(), Vec::new(), Vec::new()];
        for f in frames {
            for px in f.chunks_exact(3).step_by(stride.max(1)) {
                for c in 0..3 {
                    columns[c].push(px[c] as f64 / 255.0);
                }
            }
        }
        Self::of_columns(columns, frames.len() as u64, true)
    }

    /// Both episodes' statistics as one.
    pub fn merge(&self, other: &FeatureStats) -> FeatureStats {
        let (n1, n2) = (self.count as f64, other.count as f64);
        let n = (n1 + n2).max(1.0);
        let mut out = self.clone();
        out.count = self.count + other.count;
        for j in 0..self.mean.len().min(other.mean.len()) {
            let mean = (n1 * self.mean[j] + n2 * other.mean[j]) / n;
            let var = (n1 * (self.std[j].powi(2) + (self.mean[j] - mean).powi(2))
                + n2 * (other.std[j].powi(2) + (other.mean[j] - mean).powi(2)))
                / n;
            out.mean[j] = mean;
            out.std[j] = var.sqrt();
            out.min[j] = self.min[j].min(other.min[j]);
            out.max[j] = self.max[j].max(other.max[j]);
            for k in 0..QUANTILES.len() {
                out.quantiles[k][j] = (n1 * self.quantiles[k][j] + n2 * other.quantiles[k][j]) / n;
            }
        }
        out
    }

    fn shaped(&self, v: &[f64]) -> Value {
        if self.image {
            json!(v.iter().map(|x| json!([[x]])).collect::<Vec<_>>())
        } else {
            json!(v)
        }
    }

    pub fn to_json(&self) -> Value {
        let mut m = Map::new();
        m.insert("min".into(), self.shaped(&self.min));
        m.insert("max".into(), self.shaped(&self.max));
        m.insert("mean".into(), self.shaped(&self.mean));
        m.insert("std".into(), self.shaped(&self.std));
        m.insert("count".into(), json!([self.count]));
        for (k, (name, _)) in QUANTILES.iter().enumerate() {
            m.insert((*name).into(), self.shaped(&self.quantiles[k]));
        }
        Value::Object(m)
    }

    pub fn from_json(key: &str, v: &Value) -> Result<Self, StatsFieldError> {
        let flat = |name: &str| -> Result<Vec<f64>, StatsFieldError> {
            let field = || format!("{key}.{name}");
            let a = v.get(name).and_then(Value::as_array).ok_or_else(|| StatsFieldError::Missing(field()))?;
            a.iter()
                .map(|x| {
                    let mut x = x;
                    while let Some(inner) = x.as_array().and_then(|a| a.first()) {
                        x = inner;
                    }
                    x.as_f64().ok_or_else(|| StatsFieldError::NotANumber(field()))
                })
                .collect()
        };
        let image = v.get("mean").and_then(|m| m.get(0)).is_some_and(Value::is_array);
        let count = flat("count")?.first().copied().unwrap_or(0.0) as u64;
        let mut quantiles: [Vec<f64>; 5] = Default::default();
        for (k, (name, _)) in QUANTILES.iter().enumerate() {
            quantiles[k] = flat(name).unwrap_or_else(|_| flat("mean").unwrap_or_default());
        }
        Ok(FeatureStats {
            image,
            count,
            min: flat("min")?,
            max: flat("max")?,
            mean: flat("mean")?,
            std: flat("std")?,
            quantiles,
        })
    }
}

/// A feature's statistic in `stats.json` that is absent or not numbers.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum StatsFieldError {
    #[error("`{0}` is missing")]
    Missing(String),
    #[error("`{0}` holds a non-number")]
    NotANumber(String),
}

/// All features' statistics.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DatasetStats(pub BTreeMap<String, FeatureStats>);

impl DatasetStats {
    pub fn merge(&mut self, episode: &DatasetStats) {
        for (k, s) in &episode.0 {
            let merged = match self.0.get(k) {
                Some(old) => old.merge(s),
                None => s.clone(),
            };
            self.0.insert(k.clone(), merged);
        }
    }

    pub fn to_json(&self) -> Value {
        Value::Object(self.0.iter().map(|(k, s)| (k.clone(), s.to_json())).collect())
    }

    pub fn load(path: &std::path::Path) -> Result<Option<Self>, DataError> {
        let text = match std::fs::read_to_string(path) {
            Ok(t) => t,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(DataError::file(path, e)),
        };
        let v: Value = serde_json::from_str(&text).map_err(|e| DataError::file(path, e))?;
        let obj = v.as_object().ok_or_else(|| DataError::file(path, "not a JSON object"))?;
        let mut out = BTreeMap::new();
        for (k, s) in obj {
            out.insert(k.clone(), FeatureStats::from_json(k, s).map_err(|e| DataError::file(path, e))?);
        }
        Ok(Some(DatasetStats(out)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn merging_two_halves_equals_the_whole() {
        let a: Vec<f32> = (0..100).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..60).map(|i| 2.0 + (i as f32 * 0.11).cos()).collect();
        let whole: Vec<f32> = a.iter().chain(&b).copied().collect();
        let merged = FeatureStats::of_vectors(&a, 1).merge(&FeatureStats::of_vectors(&b, 1));
        let direct = FeatureStats::of_vectors(&whole, 1);
        assert_eq!(merged.count, 160);
        assert!((merged.mean[0] - direct.mean[0]).abs() < 1e-9);
        assert!((merged.std[0] - direct.std[0]).abs() < 1e-9);
        assert_eq!((merged.min[0], merged.max[0]), (direct.min[0], direct.max[0]));
    }

    #[test]
    fn images_are_per_channel_in_unit_range_and_round_trip_json() {
        let frame: Vec<u8> = (0..64).flat_map(|i| [255u8, (i * 4) as u8, 0]).collect();
        let s = FeatureStats::of_images(&[frame], 1);
        assert_eq!((s.mean[0], s.mean[2]), (1.0, 0.0));
        let v = s.to_json();
        assert_eq!(v["mean"][0], json!([[1.0]]));
        assert_eq!(FeatureStats::from_json("img", &v).unwrap(), s);
    }
}
