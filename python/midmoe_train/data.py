"""Episodes in memory: frames, joints, actions and the stage-1 targets of every frame.

Reads a directory of ALOHA-layout HDF5 episodes (`midmoe demos`, world/src/record.rs) and,
for stage 1, the `midmoe relabel` output beside it; for stage 2, the `midmoe weights` output.
Every frame of every episode is one sample. Bad input is a `DataError` naming the file and
what is wrong with it.

Targets of the four experts (all in the expert's camera, normalised image coordinates
u = x / W, v = y / H as the heads decode them; NaN where a frame has none):
  bbox2d       /world/boxes/<cam> / (W, H, W, H)                              [4]
  trace2d      relabel <cam>_<arm>_trace2d.npy                                [P, 2]
  trace_depth  relabel <cam>_<arm>_trace_depth.npy (u, v, depth m)            [P, 3]
  grasp        the object's centre, the end effector's point and orientation at the
               first frame the grasping arm's fingers touch an object, in the camera
               frame at t (OpenCV: x right, y down, z forward; the relabelled trace's
               depth and rotation at that frame, unprojected with the recorded K):
               centroid xyz, offset xyz (grasp point - centroid), quaternion wxyz   [10]
`<arm>` is the episode's grasping arm: the one whose fingers touch first (for a task
without a contact, the arm that moves more).
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import numpy as np

import midmoe_rig

# The simulated rig's cameras and arms in the policy's order (its cameras 0..3 take them).
_RIG = midmoe_rig.load(midmoe_rig.ALOHA_SIM)
CAMERAS = _RIG.camera_names
ARMS = _RIG.arm_names


class DataError(ValueError):
    """An episode, a label file or a dataset that cannot be used; the message says which."""


@dataclass
class Episode:
    name: str
    images: np.ndarray          # u8 [T, n_cameras, H, W, 3]
    qpos: np.ndarray            # f32 [T, 14]
    action: np.ndarray          # f32 [T, 14]
    targets: dict[str, np.ndarray] = field(default_factory=dict)  # kind -> f32 [T, ...]
    weight: np.ndarray | None = None                               # f32 [T]
    attrs: dict = field(default_factory=dict)

    @property
    def frames(self) -> int:
        return int(self.qpos.shape[0])


def episode_files(dataset: str) -> list[str]:
    if not os.path.isdir(dataset):
        raise DataError(f"{dataset}: not a directory")
    names = sorted((f for f in os.listdir(dataset) if f.endswith((".hdf5", ".h5"))),
                   key=_natural)
    if not names:
        raise DataError(f"{dataset}: no episode files (*.hdf5, *.h5) in it")
    return [os.path.join(dataset, n) for n in names]


def _natural(name: str):
    stem = os.path.splitext(name)[0]
    digits = "".join(c for c in stem if c.isdigit())
    return (stem.rstrip("0123456789"), int(digits) if digits else -1, stem)


def split_by_episode(names: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """Train / validation episode names: a seeded shuffle, at least one of each when there
    are two or more episodes."""
    if not names:
        raise DataError("the dataset is empty")
    order = list(names)
    np.random.default_rng(seed).shuffle(order)
    n_val = 0 if len(order) < 2 else max(1, int(round(val_fraction * len(order))))
    return sorted(order[n_val:], key=_natural), sorted(order[:n_val], key=_natural)


def _read(f, key: str, path: str) -> np.ndarray:
    if key not in f:
        raise DataError(f"{path}: no /{key} (an ALOHA episode from `midmoe demos`?)")
    return f[key][()]


def load_episode(path: str, n_cameras: int, size: tuple[int, int]) -> Episode:
    """One episode's frames (the first `n_cameras` of CAMERAS), joints and actions."""
    import h5py

    name = os.path.splitext(os.path.basename(path))[0]
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise DataError(f"{path}: not a readable HDF5 file ({e})") from None
    with f:
        qpos = _read(f, "observations/qpos", path).astype(np.float32)
        action = _read(f, "action", path).astype(np.float32)
        if qpos.ndim != 2 or action.shape != qpos.shape:
            raise DataError(f"{path}: qpos {qpos.shape} and action {action.shape} differ")
        imgs = []
        for cam in CAMERAS[:n_cameras]:
            im = _read(f, f"observations/images/{cam}", path)
            if im.shape != (qpos.shape[0], size[0], size[1], 3) or im.dtype != np.uint8:
                raise DataError(f"{path}: {cam} frames are {im.dtype} {im.shape}; the config "
                                f"takes uint8 [{qpos.shape[0]}, {size[0]}, {size[1]}, 3] "
                                f"(record with --camera-size {size[0]}x{size[1]})")
            imgs.append(im)
        attrs = {k: (v.item() if hasattr(v, "item") else v) for k, v in f.attrs.items()
                 if k in ("task", "seed", "sim", "mujoco", "gym_aloha", "assets_sha256")}
        world = _world(f) if "world" in f else None
    ep = Episode(name, np.stack(imgs, axis=1), qpos, action, attrs=attrs)
    ep.attrs["_world"] = world
    return ep


def _world(f) -> dict:
    w = {"contacts": f["world/contacts"][()] if "world/contacts" in f else None,
         "objects": {k: f[f"world/objects/{k}"][()] for k in f["world/objects"]}
         if "world/objects" in f else {},
         "boxes": {k: f[f"world/boxes/{k}"][()] for k in f["world/boxes"]}
         if "world/boxes" in f else {},
         "cameras": {}}
    for cam in f.get("world/cameras", {}):
        g = f[f"world/cameras/{cam}"]
        w["cameras"][cam] = {"K": g["intrinsics"][()], "pose": g["world_from_camera"][()]}
    return w


def grasping_arm(contacts: np.ndarray | None, qpos: np.ndarray) -> int:
    """0 (left) or 1 (right): whose fingers touch first, else whose joints move more."""
    if contacts is not None and contacts.any():
        first = [int(np.argmax(contacts[:, a] > 0)) if contacts[:, a].any() else 1 << 30
                 for a in range(2)]
        return int(np.argmin(first))
    motion = [float(np.abs(np.diff(qpos[:, 7 * a:7 * a + 6], axis=0)).sum()) for a in range(2)]
    return int(np.argmax(motion))


def _quat_conj_mul_vec(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate v [.., 3] by the inverse of the unit quaternion q (w, x, y, z)."""
    w, u = q[..., :1], -q[..., 1:]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def expert_targets(ep: Episode, labels_dir: str, kinds: list[tuple[str, int]]) -> None:
    """Fills `ep.targets` for every (kind, camera) the experts need; raises DataError when a
    label is missing (an episode without labels)."""
    world = ep.attrs.get("_world")
    lab = os.path.join(labels_dir, ep.name)
    if not os.path.isfile(os.path.join(lab, "labels.json")):
        raise DataError(f"{ep.name}: no labels in {lab} (run `midmoe relabel --dataset ... "
                        f"--out {labels_dir}` first)")
    arm = ARMS[grasping_arm(world["contacts"] if world else None, ep.qpos)]
    T = ep.frames
    H, W = ep.images.shape[2:4]

    def npy(name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
        p = os.path.join(lab, name)
        if not os.path.isfile(p):
            raise DataError(f"{ep.name}: no {p} (relabel with this camera)")
        a = np.load(p).astype(np.float32)
        if a.shape[0] != T or a.shape[1:] != shape_tail:
            raise DataError(f"{p}: shape {a.shape}, expected [{T}, {', '.join(map(str, shape_tail))}]")
        return a

    from midmoe_ref.config import TRACE_P
    for kind, cam_idx in kinds:
        cam = CAMERAS[cam_idx]
        key = f"{kind}@{cam_idx}"
        if kind == "bbox2d":
            if not world or cam not in world["boxes"]:
                raise DataError(f"{ep.name}: no /world/boxes/{cam} (a simulator's episode)")
            ep.targets[key] = (world["boxes"][cam] / np.array([W, H, W, H])).astype(np.float32)
        elif kind == "trace2d":
            ep.targets[key] = npy(f"{cam}_{arm}_trace2d.npy", (TRACE_P, 2))
        elif kind == "trace_depth":
            ep.targets[key] = npy(f"{cam}_{arm}_trace_depth.npy", (TRACE_P, 3))
        elif kind == "grasp":
            ep.targets[key] = _grasp_targets(ep, world, cam, arm, lab, npy)
        else:
            raise DataError(f"expert kind {kind!r}: no stage-1 target is defined for it")


def _grasp_targets(ep, world, cam, arm, lab, npy) -> np.ndarray:
    T = ep.frames
    out = np.full((T, 10), np.nan, dtype=np.float32)
    if not world or world["contacts"] is None or not world["objects"] or cam not in world["cameras"]:
        raise DataError(f"{ep.name}: grasp targets need /world/contacts, /world/objects and "
                        f"/world/cameras/{cam}")
    a = ARMS.index(arm)
    touch = world["contacts"][:, a] > 0
    if not touch.any():
        return out  # no grasp in this episode: no grasp target
    tc = int(np.argmax(touch))
    meta = json.load(open(os.path.join(lab, "labels.json")))
    stride = int(meta["horizon"]["stride"])
    depth = npy(f"{cam}_{arm}_trace_depth.npy", (10, 3))
    pose = npy(f"{cam}_{arm}_trace_pose.npy", (10, 6))
    K = world["cameras"][cam]["K"]
    H, W = ep.images.shape[2:4]
    poses = world["cameras"][cam]["pose"]                      # [T, 7] world_from_camera
    obj = next(iter(world["objects"].values()))[:, :3]         # [T, 3] the task's object
    # The grasp point and orientation at tc: point 0 of the trace seen from tc - stride,
    # which is the camera frame at t only for a camera that does not move.
    src = tc - stride
    if not np.allclose(poses, poses[:1], atol=1e-9):
        raise moving_camera_error(ep.name, cam)
    if src < 0:
        return out  # touched before one trace stride had passed: no grasp target
    u, v, z = depth[src, 0]
    x_px, y_px = u * W, v * H
    g_cam = np.array([(x_px - K[0, 2]) * z / K[0, 0], (y_px - K[1, 2]) * z / K[1, 1], z])
    q = pose[src, 0, 2:6]
    # The object's centre in the camera frame at every t.
    c_cam = _quat_conj_mul_vec(poses[:, 3:7], obj - poses[:, :3])
    out[:, 0:3] = c_cam
    out[:, 3:6] = g_cam[None, :] - c_cam
    out[:, 6:10] = q[None, :]
    return out


def moving_camera_error(name: str, cam: str) -> DataError:
    return DataError(f"{name}: {cam} moves; grasp targets are made for a fixed camera only "
                     f"(give the grasp expert the overhead camera)")


def attach_weights(ep: Episode, weights_dir: str) -> None:
    p = os.path.join(weights_dir, ep.name, "weights.npy")
    if not os.path.isfile(p):
        raise DataError(f"{ep.name}: no {p} (run `midmoe weights` over the dataset first)")
    w = np.load(p).astype(np.float32)
    if w.shape != (ep.frames,):
        raise DataError(f"{p}: shape {w.shape}, expected [{ep.frames}]")
    # A frame where no expert is measurable has no weight (NaN): it keeps the mean weight.
    mean = float(np.nanmean(w)) if np.isfinite(w).any() else 1.0
    ep.weight = np.where(np.isfinite(w), w, mean).astype(np.float32)


def action_chunks(action: np.ndarray, chunk: int) -> np.ndarray:
    """[T, D] -> [T, chunk, D]: actions t .. t+chunk-1, the last action repeated past the end
    (the arm holds its final command)."""
    T = action.shape[0]
    idx = np.minimum(np.arange(T)[:, None] + np.arange(chunk)[None, :], T - 1)
    return action[idx]


# -------------------------------------------------------------------------------------
# Normalisation statistics (models/src/normalization.rs)
# -------------------------------------------------------------------------------------
MIN_SCALE = 1e-2  # a joint that never moves in the data keeps a sane scale


def statistics(episodes: list[Episode]) -> dict[str, np.ndarray]:
    """qpos: mean and std; actions: mid-range and half-range (so training actions span
    [-1, 1], where DDIM clips x0). Scales floored at MIN_SCALE."""
    if not episodes:
        raise DataError("no training episodes to compute statistics over")
    q = np.concatenate([e.qpos for e in episodes]).astype(np.float64)
    a = np.concatenate([e.action for e in episodes]).astype(np.float64)
    lo, hi = a.min(0), a.max(0)
    return {
        "normalization.qpos.offset": q.mean(0).astype(np.float32),
        "normalization.qpos.scale": np.maximum(q.std(0), MIN_SCALE).astype(np.float32),
        "normalization.action.offset": ((hi + lo) / 2).astype(np.float32),
        "normalization.action.scale": np.maximum((hi - lo) / 2, MIN_SCALE).astype(np.float32),
    }
