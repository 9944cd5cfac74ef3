#!/usr/bin/env python3
"""Writes the tiny ALOHA-layout episodes runtime/tests/observe.rs replays.

Regenerate (h5py + numpy; e.g. the venv at target/torch-venv, `pip install h5py` if missing):

    target/torch-venv/bin/python scripts/golden/make_episode.py runtime/tests/data

Good episode, aloha_tiny.hdf5 (T = 20, cameras cam_high, cam_low, cam_left_wrist,
cam_right_wrist, index c = 0..3, frames 48x64, gzip-compressed chunks of one frame):

    /observations/images/<cam>[t, y, x, ch] = (t*7 + c*50 + x + y + ch*3) % 256   uint8
    /observations/qpos[t, j]                = sin(0.3*t + 0.5*j)                 float64
    /action[t, j]                           = cos(0.2*t + 0.25*j) * 0.5 + 0.01*j  float64
    /observations/qvel, /observations/effort: zeros [T, 14] (present in ALOHA files, ignored)
    root attributes sim = False, compress = False (as ALOHA's record_episodes.py writes them)

aloha_tiny_f32.hdf5: the same with qpos/action stored as float32.

Bad episodes (each differs from the good one in one way), for the error tests:
  bad_no_action.hdf5         /action missing
  bad_mismatched_t.hdf5      /action has T = 19
  bad_image_rank.hdf5        cam_low is [T, H, W] (rank 3)
  bad_image_dtype.hdf5       cam_left_wrist is uint16
  bad_camera_size.hdf5       cam_right_wrist is 40x64
  bad_qpos_width.hdf5        /action is [T, 13] while qpos is [T, 14]
  bad_compressed.hdf5        ALOHA compress=True layout: root attr compress, images [T, L] uint8
  bad_compress_attr.hdf5     root attr compress = True over raw images (the flag alone refuses)
  bad_not_hdf5.hdf5          a text file
  bad_truncated.hdf5         the first half of aloha_tiny.hdf5
"""

import os
import sys

import h5py
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "python"))
import midmoe_rig  # noqa: E402  (python/: the rig files' reader)

_RIG = midmoe_rig.load(midmoe_rig.ALOHA_SIM)
# The rig's cameras in its order, and its joint vector's width (each arm's joints).
CAMERAS = list(_RIG.camera_names)
T, H, W, J = 20, 48, 64, _RIG.joint_vector_width


def frames(c):
    t = np.arange(T)[:, None, None, None]
    y = np.arange(H)[None, :, None, None]
    x = np.arange(W)[None, None, :, None]
    ch = np.arange(3)[None, None, None, :]
    return ((t * 7 + c * 50 + x + y + ch * 3) % 256).astype(np.uint8)


def qpos():
    t = np.arange(T)[:, None]
    j = np.arange(J)[None, :]
    return np.sin(0.3 * t + 0.5 * j)


def action():
    t = np.arange(T)[:, None]
    j = np.arange(J)[None, :]
    return np.cos(0.2 * t + 0.25 * j) * 0.5 + 0.01 * j


def write(path, *, float_type=np.float64, drop=(), override=None, attrs=None):
    """Writes the good episode, minus datasets in `drop`, with `override` replacing some."""
    override = override or {}
    attrs = {"sim": False, "compress": False, **(attrs or {})}
    data = {f"observations/images/{cam}": frames(c) for c, cam in enumerate(CAMERAS)}
    data["observations/qpos"] = qpos().astype(float_type)
    data["observations/qvel"] = np.zeros((T, J), float_type)
    data["observations/effort"] = np.zeros((T, J), float_type)
    data["action"] = action().astype(float_type)
    data.update(override)
    with h5py.File(path, "w") as f:
        for key, value in attrs.items():
            f.attrs[key] = value
        for name, value in data.items():
            if name in drop:
                continue
            if name.startswith("observations/images/"):
                f.create_dataset(name, data=value, chunks=(1,) + value.shape[1:], compression="gzip")
            else:
                f.create_dataset(name, data=value)


def main(out_dir):
    os.makedirs(out_dir, exist_ok=True)
    p = lambda name: os.path.join(out_dir, name)
    write(p("aloha_tiny.hdf5"))
    write(p("aloha_tiny_f32.hdf5"), float_type=np.float32)
    write(p("bad_no_action.hdf5"), drop={"action"})
    write(p("bad_mismatched_t.hdf5"), override={"action": action()[: T - 1]})
    write(p("bad_image_rank.hdf5"), override={"observations/images/cam_low": frames(1)[..., 0]})
    write(
        p("bad_image_dtype.hdf5"),
        override={"observations/images/cam_left_wrist": frames(2).astype(np.uint16)},
    )
    write(p("bad_camera_size.hdf5"), override={"observations/images/cam_right_wrist": frames(3)[:, :40]})
    write(p("bad_qpos_width.hdf5"), override={"action": action()[:, : J - 1]})
    # ALOHA's record_episodes.py with compress=True: padded JPEG bytes per step, 2-D.
    jpeg_like = np.zeros((T, 200), np.uint8)
    write(
        p("bad_compressed.hdf5"),
        override={f"observations/images/{cam}": jpeg_like for cam in CAMERAS},
        attrs={"compress": True},
    )
    write(p("bad_compress_attr.hdf5"), attrs={"compress": True})
    with open(p("bad_not_hdf5.hdf5"), "w") as f:
        f.write("this is a text file, not an HDF5 episode\n")
    with open(p("aloha_tiny.hdf5"), "rb") as f:
        good = f.read()
    with open(p("bad_truncated.hdf5"), "wb") as f:
        f.write(good[: len(good) // 2])


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "runtime/tests/data")
