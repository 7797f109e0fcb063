"""ppgeo_export: PPGeo networks in torch, checkpoint loading, and ONNX export for ppgeo-rt.

Modules, one concept each:
  encoders     ResNet encoders with ImageNet normalisation inside (DepthNet/PoseNet/visual encoder)
  depth        monodepth2-style DepthDecoder and the DepthNet wrapper
  pose         PoseDecoder, PoseNet (ego-motion + intrinsics heads) and the stage-2 MotionNet
  policy       CILRS and the GRU waypoint planner
  checkpoints  loaders for every checkpoint layout, with strict key checks
  untrained    seeded random init with calibrated BatchNorm statistics
  preprocess   the camera-frame preprocessing the runtime must reproduce
  networks     the six networks as exported, built from checkpoints or seeded weights
  tracing      a network traced to an ONNX file
  ort          onnxruntime sessions and runs
  parity       an ONNX file in onnxruntime against the torch float64 reference
  frames       synthetic and real camera frames for the fixtures and the calibration
  golden       golden fixtures (golden/) for the runtime's parity tests
  accuracy     the accuracy bound reduced-precision paths must meet against fp32
  quantize     int8 calibration, the QDQ copies and their check against fp32
  manifest     manifest.json
  exporter     the export step: all of the above in order
  errors       ExportError
  synthetic    a ray-cast textured box sequence with known K, depth and motion
  photometric  monodepth2/PPGeo warp, SSIM, reprojection loss and auto-masking in torch
  photometric_fixtures  reference/ fixtures for the Rust photometric check
  cli          `python -m ppgeo_export`
"""

INPUT_HEIGHT = 160
INPUT_WIDTH = 320
