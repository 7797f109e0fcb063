"""ppgeo_train: PPGeo's self-supervised pre-training and policy fine-tuning, on the export's
networks, writing checkpoints in the official layouts the export loads.

Modules, one concept each:
  data      frame sequences (simulator episodes, camera frames, video, the synthetic sequence),
            triplets with PPGeo's colour augmentation, labelled expert steps
  warp      batched view synthesis and the photometric losses
  stage1    DepthNet + PoseNet with the intrinsics heads (Lightning `model.` layout)
  stage2    the visual encoder's ego-motion through the frozen stage 1 (`motionnet.` layout)
  bc        CILRS and the waypoint planner by behaviour cloning (DI-drive / PPGeo layouts)
  engine    the shared loop: DDP under torchrun, global-batch BatchNorm, resume, progress, plot
  geometry  stage 1's intrinsics, depth and ego-motion against ground truth
  cli       `python -m ppgeo_train`
"""
