"""A camera driver in Python: publishes frames into the ppgeo daemon over iceoryx2 (PyPI `iceoryx2`).

    python examples/python/camera_publisher.py [--service ppgeo/camera/front] [--rate 10] [IMAGE ...]

Frames are RGB8 at their own size (>= 320x180); without images, a synthetic gradient is sent.
The header layout is docs/interfaces.md's CameraHeader; the type name must be "CameraHeader".
"""
import argparse
import ctypes
import time

import iceoryx2 as iox2
import numpy as np

MAGIC = 0x50504746


class CameraHeader(ctypes.Structure):
    _fields_ = [("magic", ctypes.c_uint32), ("version", ctypes.c_uint16), ("format", ctypes.c_uint16),
                ("width", ctypes.c_uint32), ("height", ctypes.c_uint32), ("stride", ctypes.c_uint32),
                ("reserved", ctypes.c_uint32), ("sequence", ctypes.c_uint64), ("timestamp_ns", ctypes.c_uint64)]

    @staticmethod
    def type_name() -> str:
        return "CameraHeader"


def open_publisher(service: str, max_bytes: int):
    iox2.set_log_level_from_env_or(iox2.LogLevel.Error)
    node = iox2.NodeBuilder.new().create(iox2.ServiceType.Ipc)
    svc = (node.service_builder(iox2.ServiceName.new(service))
           .publish_subscribe(iox2.Slice[ctypes.c_uint8]).user_header(CameraHeader)
           .max_publishers(2).max_subscribers(4).subscriber_max_buffer_size(4)
           .subscriber_max_borrowed_samples(3).history_size(0).open_or_create())
    pub = (svc.publisher_builder().initial_max_slice_len(max_bytes)
           .allocation_strategy(iox2.AllocationStrategy.PowerOfTwo).create())
    return node, svc, pub


def publish(pub, rgb: np.ndarray, sequence: int) -> None:
    h, w, _ = rgb.shape
    data = np.ascontiguousarray(rgb, dtype=np.uint8).tobytes()
    sample = pub.loan_slice_uninit(len(data))
    ctypes.memmove(sample.payload().as_ptr(), data, len(data))
    hdr = sample.user_header().contents
    hdr.magic, hdr.version, hdr.format = MAGIC, 1, 0
    hdr.width, hdr.height, hdr.stride, hdr.reserved = w, h, w * 3, 0
    hdr.sequence = sequence
    hdr.timestamp_ns = time.clock_gettime_ns(time.CLOCK_MONOTONIC)
    sample.assume_init().send()


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("images", nargs="*")
    p.add_argument("--service", default="ppgeo/camera/front")
    p.add_argument("--rate", type=float, default=10.0)
    p.add_argument("--count", type=int, default=0, help="frames to send (0: until Ctrl-C)")
    a = p.parse_args()
    if a.images:
        from PIL import Image
        frames = [np.asarray(Image.open(f).convert("RGB")) for f in a.images]
    else:
        yy, xx = np.mgrid[0:360, 0:640]
        frames = [np.stack([xx * 255 // 639, yy * 255 // 359, np.full_like(xx, 90)], -1).astype(np.uint8)]
    node, svc, pub = open_publisher(a.service, max(f.nbytes for f in frames))
    seq, start = 0, time.monotonic()
    try:
        while a.count == 0 or seq < a.count:
            time.sleep(max(0.0, start + seq / a.rate - time.monotonic()))
            publish(pub, frames[seq % len(frames)], seq)
            seq += 1
    except KeyboardInterrupt:
        pass
    finally:
        pub.delete()  # release the port cleanly so no stale resources are left behind


if __name__ == "__main__":
    main()
