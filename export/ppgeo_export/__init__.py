"""ppgeo_export: PPGeo networks in torch, checkpoint loading, and ONNX export for ppgeo-rt.

Modules, one concept each:
  encoders     ResNet encoders with ImageNet normalisation inside (DepthNet/PoseNet/visual encoder)
  depth        monodepth2-style DepthDecoder and the DepthNet wrapper
  pose         PoseDecoder, PoseNet (ego-motion + intrinsics heads) and the stage-2 MotionNet
  policy       CILRS and the GRU waypoint planner
  checkpoints  loaders for every checkpoint layout, with strict key checks
  untrained    seeded random init with calibrated BatchNorm statistics
  preprocess   the camera-frame preprocessing the runtime must reproduce
  exporter     ONNX export, onnxruntime verification, manifest and golden fixtures
  synthetic    a ray-cast textured box sequence with known K, depth and motion (issue 6)
  photometric  monodepth2/PPGeo warp, SSIM, reprojection loss and auto-masking in torch
  photometric_fixtures  reference/ fixtures for the Rust photometric check
  cli          `python -m ppgeo_export`
"""

INPUT_HEIGHT = 160
INPUT_WIDTH = 320
