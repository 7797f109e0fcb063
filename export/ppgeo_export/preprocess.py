"""Camera-frame preprocessing, the reference the Rust runtime must match.

PPGeo feeds 320x160 RGB: the camera frame is resized to 320x180 (any source size; aspect ratio is
not preserved) and rows 10..170 are kept. The resize is PIL's BILINEAR (a convolution filter whose
support widens with the downscale factor, i.e. antialiased), to u8, then scaled to [0,1] float.
"""
import numpy as np
from PIL import Image

RESIZE_WIDTH = 320
RESIZE_HEIGHT = 180
CROP_TOP = 10
CROP_HEIGHT = 160


def describe() -> dict:
    """The manifest's `preprocessing` entry: what the runtime must apply to a camera frame."""
    return {
        "resize": {"width": RESIZE_WIDTH, "height": RESIZE_HEIGHT,
                   "filter": "bilinear-convolution (PIL BILINEAR, antialiased when downscaling)",
                   "output": "u8"},
        "crop": {"top": CROP_TOP, "left": 0, "height": CROP_HEIGHT, "width": RESIZE_WIDTH},
        "scale": "u8 / 255 -> float32 [0,1]",
        "layout": "NCHW, RGB channel order",
        "normalisation": "ImageNet mean/std inside the encoder graphs",
    }


def resize_crop_u8(rgb: np.ndarray) -> np.ndarray:
    """HxWx3 u8 RGB -> 160x320x3 u8 RGB."""
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an HxWx3 uint8 RGB frame, got {rgb.dtype} {rgb.shape}")
    img = Image.fromarray(rgb)
    if img.size != (RESIZE_WIDTH, RESIZE_HEIGHT):
        img = img.resize((RESIZE_WIDTH, RESIZE_HEIGHT), Image.BILINEAR)
    return np.asarray(img)[CROP_TOP:CROP_TOP + CROP_HEIGHT]


def to_tensor(rgb: np.ndarray) -> np.ndarray:
    """HxWx3 u8 RGB camera frame -> [1,3,160,320] float32 in [0,1]."""
    x = resize_crop_u8(rgb).astype(np.float32) / 255.0
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])
