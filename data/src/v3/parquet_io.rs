//! The three parquet files of a v3 dataset: rows, episode metadata, tasks.
//! Reading checks every column it needs by name and type, and says which
//! file and which column when one is wrong.

use std::collections::HashMap;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

use arrow_array::builder::{ListBuilder, StringBuilder};
use arrow_array::{
    Array, ArrayRef, FixedSizeListArray, Float32Array, Float64Array, Int64Array, ListArray, RecordBatch, StringArray,
};
use arrow_schema::{DataType, Field, Schema};
use parquet::arrow::arrow_reader::ParquetRecordBatchReaderBuilder;
use parquet::arrow::ArrowWriter;
use parquet::basic::Compression;
use parquet::file::metadata::KeyValue;
use parquet::file::properties::WriterProperties;

use crate::DataError;

/// The rows of one episode (`data/…parquet`).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct DataRows {
    pub state_dim: usize,
    pub action_dim: usize,
    /// Row-major, `len × state_dim`.
    pub state: Vec<f32>,
    pub action: Vec<f32>,
    pub timestamp: Vec<f32>,
    pub frame_index: Vec<i64>,
    pub episode_index: Vec<i64>,
    pub index: Vec<i64>,
    pub task_index: Vec<i64>,
}

impl DataRows {
    pub fn len(&self) -> usize {
        self.timestamp.len()
    }

    pub fn is_empty(&self) -> bool {
        self.timestamp.is_empty()
    }
}

/// Where one camera's frames of an episode are: `videos/<key>/…` columns.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeVideo {
    /// The camera's feature key (`observation.images.top`).
    pub key: String,
    pub chunk: i64,
    pub file: i64,
    /// The episode's span in that file, s.
    pub from_s: f64,
    pub to_s: f64,
}

/// One row of `meta/episodes/…parquet`.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeMeta {
    pub episode_index: i64,
    pub tasks: Vec<String>,
    pub length: i64,
    pub data_chunk: i64,
    pub data_file: i64,
    pub from_index: i64,
    pub to_index: i64,
    /// Where each camera's frames of the episode are.
    pub videos: Vec<EpisodeVideo>,
    pub meta_chunk: i64,
    pub meta_file: i64,
    /// Frames whose period strayed from 1/fps by more than the tolerance.
    pub off_period_frames: i64,
    /// Largest |period − 1/fps|, s.
    pub max_period_error_s: f64,
    /// Rows that carried a camera frame older than a period and a half.
    pub stale_camera_frames: i64,
    /// The sim's scene seed, for a simulated episode (null otherwise), so
    /// that an evaluation can keep clear of the seeds a policy trained on.
    pub sim_seed: Option<i64>,
}

fn err(path: &Path, e: impl std::fmt::Display) -> DataError {
    DataError::file(path, e)
}

fn vector(values: &[f32], dim: usize) -> Result<ArrayRef, arrow_schema::ArrowError> {
    let item = Arc::new(Field::new("item", DataType::Float32, true));
    Ok(Arc::new(FixedSizeListArray::try_new(item, dim as i32, Arc::new(Float32Array::from(values.to_vec())), None)?))
}

fn i64s(v: &[i64]) -> ArrayRef {
    Arc::new(Int64Array::from(v.to_vec()))
}

fn write_batch(path: &Path, batch: &RecordBatch) -> Result<(), DataError> {
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| err(dir, e))?;
    }
    let file = File::create(path).map_err(|e| err(path, e))?;
    // The schema's metadata (pandas' index for tasks) goes into the file's
    // key-value metadata, where pyarrow and pandas look for it.
    let kv: Vec<KeyValue> =
        batch.schema().metadata().iter().map(|(k, v)| KeyValue::new(k.clone(), v.clone())).collect();
    let props = WriterProperties::builder()
        .set_compression(Compression::SNAPPY)
        .set_key_value_metadata((!kv.is_empty()).then_some(kv))
        .build();
    let mut w = ArrowWriter::try_new(file, batch.schema(), Some(props)).map_err(|e| err(path, e))?;
    w.write(batch).map_err(|e| err(path, e))?;
    let file = w.into_inner().map_err(|e| err(path, e))?;
    file.sync_all().map_err(|e| err(path, e))
}

fn read_batches(path: &Path) -> Result<(Arc<Schema>, Vec<RecordBatch>), DataError> {
    let file = File::open(path).map_err(|e| err(path, e))?;
    let builder =
        ParquetRecordBatchReaderBuilder::try_new(file).map_err(|e| err(path, format!("not a parquet file: {e}")))?;
    let schema = builder.schema().clone();
    let reader = builder.build().map_err(|e| err(path, e))?;
    let batches = reader.collect::<Result<Vec<_>, _>>().map_err(|e| err(path, e))?;
    Ok((schema, batches))
}

fn column<'a, T: 'static>(path: &Path, batch: &'a RecordBatch, name: &str, kind: &str) -> Result<&'a T, DataError> {
    let c = batch.column_by_name(name).ok_or_else(|| err(path, format!("no column `{name}`")))?;
    c.as_any()
        .downcast_ref::<T>()
        .ok_or_else(|| err(path, format!("column `{name}` is {}, expected {kind}", c.data_type())))
}

/// A `fixed_size_list<float32>` (what this writer and `datasets` write) or
/// a `list<float32>` column, flattened; returns the values and the width.
fn read_vectors(path: &Path, batch: &RecordBatch, name: &str) -> Result<(Vec<f32>, usize), DataError> {
    let c = batch.column_by_name(name).ok_or_else(|| err(path, format!("no column `{name}`")))?;
    let floats = |a: &ArrayRef| -> Result<Vec<f32>, DataError> {
        let f = a
            .as_any()
            .downcast_ref::<Float32Array>()
            .ok_or_else(|| err(path, format!("column `{name}` holds {}, expected float32", a.data_type())))?;
        Ok(f.values().to_vec())
    };
    if let Some(l) = c.as_any().downcast_ref::<FixedSizeListArray>() {
        return Ok((floats(l.values())?, l.value_length() as usize));
    }
    if let Some(l) = c.as_any().downcast_ref::<ListArray>() {
        let dim = if l.is_empty() { 0 } else { l.value_length(0) as usize };
        if (0..l.len()).any(|i| l.value_length(i) as usize != dim) {
            return Err(err(path, format!("column `{name}`: rows of different lengths")));
        }
        return Ok((floats(l.values())?, dim));
    }
    Err(err(path, format!("column `{name}` is {}, expected a list of float32", c.data_type())))
}

pub fn write_data(path: &Path, rows: &DataRows) -> Result<(), DataError> {
    let batch = RecordBatch::try_from_iter([
        ("observation.state", vector(&rows.state, rows.state_dim).map_err(|e| err(path, e))?),
        ("action", vector(&rows.action, rows.action_dim).map_err(|e| err(path, e))?),
        ("timestamp", Arc::new(Float32Array::from(rows.timestamp.clone())) as ArrayRef),
        ("frame_index", i64s(&rows.frame_index)),
        ("episode_index", i64s(&rows.episode_index)),
        ("index", i64s(&rows.index)),
        ("task_index", i64s(&rows.task_index)),
    ])
    .map_err(|e| err(path, e))?;
    write_batch(path, &batch)
}

pub fn read_data(path: &Path) -> Result<DataRows, DataError> {
    let (_, batches) = read_batches(path)?;
    let mut rows = DataRows::default();
    for b in &batches {
        let (state, sd) = read_vectors(path, b, "observation.state")?;
        let (action, ad) = read_vectors(path, b, "action")?;
        (rows.state_dim, rows.action_dim) = (sd, ad);
        rows.state.extend(state);
        rows.action.extend(action);
        rows.timestamp.extend(column::<Float32Array>(path, b, "timestamp", "float32")?.values().iter());
        for (name, out) in [
            ("frame_index", &mut rows.frame_index),
            ("episode_index", &mut rows.episode_index),
            ("index", &mut rows.index),
            ("task_index", &mut rows.task_index),
        ] {
            out.extend(column::<Int64Array>(path, b, name, "int64")?.values().iter());
        }
    }
    Ok(rows)
}

impl EpisodeMeta {
    /// Camera `key`'s place in the videos.
    pub fn video(&self, key: &str) -> Option<&EpisodeVideo> {
        self.videos.iter().find(|v| v.key == key)
    }
}

pub fn write_episode_meta(path: &Path, m: &EpisodeMeta) -> Result<(), DataError> {
    let mut tasks = ListBuilder::new(StringBuilder::new());
    for t in &m.tasks {
        tasks.values().append_value(t);
    }
    tasks.append(true);
    let mut cols: Vec<(String, ArrayRef)> = vec![
        ("episode_index".into(), i64s(&[m.episode_index])),
        ("tasks".into(), Arc::new(tasks.finish())),
        ("length".into(), i64s(&[m.length])),
        ("data/chunk_index".into(), i64s(&[m.data_chunk])),
        ("data/file_index".into(), i64s(&[m.data_file])),
        ("dataset_from_index".into(), i64s(&[m.from_index])),
        ("dataset_to_index".into(), i64s(&[m.to_index])),
    ];
    for EpisodeVideo { key, chunk, file, from_s, to_s } in &m.videos {
        cols.push((format!("videos/{key}/chunk_index"), i64s(&[*chunk])));
        cols.push((format!("videos/{key}/file_index"), i64s(&[*file])));
        cols.push((format!("videos/{key}/from_timestamp"), Arc::new(Float64Array::from(vec![*from_s]))));
        cols.push((format!("videos/{key}/to_timestamp"), Arc::new(Float64Array::from(vec![*to_s]))));
    }
    cols.push(("meta/episodes/chunk_index".into(), i64s(&[m.meta_chunk])));
    cols.push(("meta/episodes/file_index".into(), i64s(&[m.meta_file])));
    cols.push(("foresight/off_period_frames".into(), i64s(&[m.off_period_frames])));
    cols.push(("foresight/max_period_error_s".into(), Arc::new(Float64Array::from(vec![m.max_period_error_s]))));
    cols.push(("foresight/stale_camera_frames".into(), i64s(&[m.stale_camera_frames])));
    cols.push(("foresight/sim_seed".into(), Arc::new(Int64Array::from(vec![m.sim_seed]))));
    let batch = RecordBatch::try_from_iter(cols).map_err(|e| err(path, e))?;
    write_batch(path, &batch)
}

pub fn read_episode_meta(path: &Path, video_keys: &[String]) -> Result<Vec<EpisodeMeta>, DataError> {
    let (_, batches) = read_batches(path)?;
    let mut out = Vec::new();
    for b in &batches {
        let int = |name: &str| column::<Int64Array>(path, b, name, "int64");
        let float = |name: &str| column::<Float64Array>(path, b, name, "float64");
        let tasks = column::<ListArray>(path, b, "tasks", "list<string>")?;
        for row in 0..b.num_rows() {
            let t = tasks.value(row);
            let t = t
                .as_any()
                .downcast_ref::<StringArray>()
                .ok_or_else(|| err(path, "column `tasks` is not a list of strings"))?;
            let mut videos = Vec::new();
            for key in video_keys {
                videos.push(EpisodeVideo {
                    key: key.clone(),
                    chunk: int(&format!("videos/{key}/chunk_index"))?.value(row),
                    file: int(&format!("videos/{key}/file_index"))?.value(row),
                    from_s: float(&format!("videos/{key}/from_timestamp"))?.value(row),
                    to_s: float(&format!("videos/{key}/to_timestamp"))?.value(row),
                });
            }
            // Ours: absent from datasets other tools wrote.
            let opt_int = |name: &str| {
                b.column_by_name(name)
                    .and_then(|c| c.as_any().downcast_ref::<Int64Array>())
                    .and_then(|a| a.is_valid(row).then(|| a.value(row)))
            };
            let opt_float = |name: &str| {
                b.column_by_name(name).and_then(|c| c.as_any().downcast_ref::<Float64Array>().map(|a| a.value(row)))
            };
            out.push(EpisodeMeta {
                episode_index: int("episode_index")?.value(row),
                tasks: (0..t.len()).map(|i| t.value(i).to_string()).collect(),
                length: int("length")?.value(row),
                data_chunk: int("data/chunk_index")?.value(row),
                data_file: int("data/file_index")?.value(row),
                from_index: int("dataset_from_index")?.value(row),
                to_index: int("dataset_to_index")?.value(row),
                videos,
                meta_chunk: opt_int("meta/episodes/chunk_index").unwrap_or(0),
                meta_file: opt_int("meta/episodes/file_index").unwrap_or(0),
                off_period_frames: opt_int("foresight/off_period_frames").unwrap_or(0),
                max_period_error_s: opt_float("foresight/max_period_error_s").unwrap_or(0.0),
                stale_camera_frames: opt_int("foresight/stale_camera_frames").unwrap_or(0),
                sim_seed: opt_int("foresight/sim_seed"),
            });
        }
    }
    Ok(out)
}

/// `meta/tasks.parquet`: `task_index` and the task text, which pandas (and
/// so LeRobot) must see as the index: the schema says so in its metadata.
pub fn write_tasks(path: &Path, tasks: &[String]) -> Result<(), DataError> {
    let pandas = serde_json::json!({
        "index_columns": ["task"],
        "column_indexes": [],
        "columns": [
            {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64", "metadata": null},
            {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": null},
        ],
        "creator": {"library": "foresight", "version": env!("CARGO_PKG_VERSION")},
        "pandas_version": "2.2.0",
    });
    let schema =
        Schema::new(vec![Field::new("task_index", DataType::Int64, false), Field::new("task", DataType::Utf8, false)])
            .with_metadata(HashMap::from([("pandas".to_string(), pandas.to_string())]));
    let indices: Vec<i64> = (0..tasks.len() as i64).collect();
    let batch =
        RecordBatch::try_new(Arc::new(schema), vec![i64s(&indices), Arc::new(StringArray::from(tasks.to_vec()))])
            .map_err(|e| err(path, e))?;
    write_batch(path, &batch)
}

pub fn read_tasks(path: &Path) -> Result<Vec<String>, DataError> {
    let (_, batches) = read_batches(path)?;
    let mut pairs = Vec::new();
    for b in &batches {
        let idx = column::<Int64Array>(path, b, "task_index", "int64")?;
        let text = column::<StringArray>(path, b, "task", "string")?;
        pairs.extend((0..b.num_rows()).map(|i| (idx.value(i), text.value(i).to_string())));
    }
    pairs.sort();
    if pairs.iter().enumerate().any(|(i, (k, _))| *k != i as i64) {
        return Err(err(path, "task_index is not 0, 1, 2, …"));
    }
    Ok(pairs.into_iter().map(|(_, t)| t).collect())
}
