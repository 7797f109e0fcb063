//! Every load-time failure is a typed error with a message that names the problem.

mod common;

use std::path::{Path, PathBuf};

use ppgeo_runtime::{Error, Manifest, Network, Threads};

/// A scratch models/ folder: the manifest (editable) and links to the real files, except those
/// listed in `copies`, which are real copies that a test may damage.
fn scratch(name: &str, copies: &[&str]) -> PathBuf {
    let src = common::models_dir();
    let dir = std::env::temp_dir().join(format!("ppgeo-errors-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    for entry in std::fs::read_dir(&src).unwrap() {
        let entry = entry.unwrap();
        let file = entry.file_name();
        let target = dir.join(&file);
        if file == "manifest.json" || copies.iter().any(|c| *c == file) {
            std::fs::copy(entry.path(), &target).unwrap();
        } else {
            std::os::unix::fs::symlink(entry.path(), &target).unwrap();
        }
    }
    dir
}

fn edit_manifest(dir: &Path, f: impl FnOnce(&mut serde_json::Value)) {
    let p = dir.join("manifest.json");
    let mut v: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&p).unwrap()).unwrap();
    f(&mut v);
    std::fs::write(&p, serde_json::to_string(&v).unwrap()).unwrap();
}

fn load_err(dir: &Path, file: &str) -> Error {
    let m = Manifest::load(dir).unwrap();
    match Network::load(&m, file, Threads(1)) {
        Ok(_) => panic!("{file} loaded but should not have"),
        Err(e) => e,
    }
}

#[test]
fn corrupted_model_file_is_a_hash_mismatch() {
    let dir = scratch("corrupt", &["motion.onnx"]);
    let p = dir.join("motion.onnx");
    let mut bytes = std::fs::read(&p).unwrap();
    let mid = bytes.len() / 2;
    bytes[mid] ^= 0x40;
    std::fs::write(&p, bytes).unwrap();
    let e = load_err(&dir, "motion.onnx");
    assert!(matches!(e, Error::HashMismatch { ref file, .. } if file == "motion.onnx"), "{e}");
    assert!(e.to_string().contains("sha256 mismatch"), "{e}");
}

#[test]
fn manifest_naming_a_missing_file() {
    let dir = scratch("missing", &[]);
    std::fs::remove_file(dir.join("planner.onnx")).unwrap();
    let e = load_err(&dir, "planner.onnx");
    assert!(matches!(e, Error::MissingModelFile { .. }), "{e}");
    assert!(e.to_string().contains("planner.onnx"));
}

#[test]
fn manifest_shape_disagreeing_with_the_model() {
    let dir = scratch("shape", &[]);
    edit_manifest(&dir, |v| v["files"]["planner.onnx"]["inputs"][0]["shape"] = serde_json::json!([1, 256]));
    let e = load_err(&dir, "planner.onnx");
    assert!(matches!(e, Error::ShapeMismatch { ref tensor, .. } if tensor == "feature"), "{e}");
}

#[test]
fn manifest_output_name_unknown_to_the_model() {
    let dir = scratch("name", &[]);
    edit_manifest(&dir, |v| v["files"]["planner.onnx"]["outputs"][0]["name"] = serde_json::json!("plan"));
    let e = load_err(&dir, "planner.onnx");
    assert!(matches!(e, Error::MissingTensor { .. }), "{e}");
}

#[test]
fn invalid_manifest_names_the_field() {
    let dir = scratch("field", &[]);
    edit_manifest(&dir, |v| v["files"]["cilrs.onnx"]["sha256"] = serde_json::json!("xyz"));
    let e = Manifest::load(&dir).unwrap_err();
    assert!(e.to_string().contains("files.cilrs.onnx.sha256"), "{e}");
    edit_manifest(&dir, |v| {
        v.as_object_mut().unwrap().remove("preprocessing");
    });
    let e = Manifest::load(&dir).unwrap_err();
    assert!(e.to_string().contains("preprocessing"), "{e}");
}
