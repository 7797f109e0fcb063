//! Reader for the export step's golden fixtures (`models/golden/index.json` + raw little-endian
//! tensors), used by the parity tests and the bench. No Python needed.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::Deserialize;

use crate::error::{Error, Result};

#[derive(Debug, Clone, Deserialize)]
pub struct Index {
    pub schema: u32,
    pub tolerance: Tolerance,
    pub fixtures: Vec<Fixture>,
    pub pairs: Vec<Pair>,
    #[serde(skip)]
    pub root: PathBuf,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Tolerance {
    pub outputs_vs_onnxruntime: f32,
    pub preprocessing: f32,
}

#[derive(Debug, Clone, Deserialize)]
pub struct TensorFile {
    pub file: String,
    pub shape: Vec<usize>,
    pub dtype: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Frame {
    pub file: String,
    pub width: u32,
    pub height: u32,
    pub format: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct CilrsInputs {
    pub speed: f32,
    pub command: String,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Fixture {
    pub name: String,
    pub frame: Frame,
    pub input: TensorFile,
    pub cilrs_inputs: CilrsInputs,
    /// network stem ("encoder", "cilrs", ...) -> output name -> tensor
    pub outputs: BTreeMap<String, BTreeMap<String, TensorFile>>,
}

#[derive(Debug, Clone, Deserialize)]
pub struct Pair {
    pub prev: String,
    pub cur: String,
    pub outputs: BTreeMap<String, BTreeMap<String, TensorFile>>,
}

impl Index {
    pub fn load(models: &Path) -> Result<Self> {
        let root = models.join("golden");
        let path = root.join("index.json");
        let text = std::fs::read_to_string(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let mut index: Index =
            serde_json::from_str(&text).map_err(|e| Error::Golden(format!("{}: {e}", path.display())))?;
        index.root = root;
        Ok(index)
    }

    pub fn read_f32(&self, t: &TensorFile) -> Result<Vec<f32>> {
        let bytes = self.read_bytes(t, "f32", 4)?;
        Ok(bytes.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
    }

    pub fn read_frame(&self, f: &Frame) -> Result<Vec<u8>> {
        let t = TensorFile {
            file: f.file.clone(),
            shape: vec![f.height as usize, f.width as usize, 3],
            dtype: "u8".into(),
        };
        self.read_bytes(&t, "u8", 1)
    }

    fn read_bytes(&self, t: &TensorFile, dtype: &str, size: usize) -> Result<Vec<u8>> {
        if t.dtype != dtype {
            return Err(Error::Golden(format!("{}: dtype {} where {dtype} was expected", t.file, t.dtype)));
        }
        let path = self.root.join(&t.file);
        let bytes = std::fs::read(&path).map_err(|source| Error::Io { path: path.clone(), source })?;
        let n: usize = t.shape.iter().product();
        if bytes.len() != n * size {
            return Err(Error::Golden(format!("{}: {} bytes for shape {:?}", t.file, bytes.len(), t.shape)));
        }
        Ok(bytes)
    }

    pub fn fixture(&self, name: &str) -> Option<&Fixture> {
        self.fixtures.iter().find(|f| f.name == name)
    }
}
