"""The world's physics and cameras: MuJoCo on gym-aloha's joint-space scenes, served to the
`midmoe world` process over stdin/stdout (docs/world.md, "Physics child protocol").

Every message either way is a little-endian u32 length, then that many bytes of UTF-8 JSON.
A `render` reply is followed by a second length-prefixed message: the raw frames. The child
knows nothing of servos, buses or midmoe's model: it steps physics on joint-space targets,
renders the cameras it is asked for, and judges the task with gym-aloha's own reward code.

Requests (`op`) and replies:
- `hello` -> versions of mujoco and gym-aloha, a SHA-256 of the assets, timestep, names.
- `reset {task, seed}` -> the initial object poses and the state (see `state()`).
- `step {ctrl: [16], hold: [16 bools], n}` -> the state after `n` physics steps with the
  position actuators' targets `ctrl` (an actuator whose `hold` is false is switched off:
  gain and bias 0, no force).
- `render {height, width, cameras: [names]}` -> camera models, then frames (HWC RGB, one
  camera after another).
- `pose {qpos: [16], bodies: [names]}` -> puts the arms at `qpos` (kinematics only, no
  step) and returns each body's world position and rotation (`xpos`, row-major `xmat`).
- `show {qpos_all, time}` -> puts the whole scene at `qpos_all` (objects too; kinematics
  only) at `time`: a render-only child mirrors the stepping one this way.
- `bye` -> the child exits.
A bad request gets `{"error": "..."}` and the child carries on.
"""

import hashlib
import json
import os
import struct
import sys

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402
from dm_control import mujoco as dm_mujoco  # noqa: E402
from gym_aloha import constants as aloha_constants  # noqa: E402
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask  # noqa: E402
from gym_aloha.utils import sample_box_pose, sample_insertion_pose  # noqa: E402

try:
    from importlib.metadata import version as _version

    GYM_ALOHA_VERSION = _version("gym-aloha")
except Exception:  # pragma: no cover - metadata missing only in odd installs
    GYM_ALOHA_VERSION = "unknown"

ASSETS = aloha_constants.ASSETS_DIR
# task -> (scene file, gym-aloha task class). Which reward counts as success is midmoe's
# rule (world/src/task.rs): lift is TransferCube's scene and reward, judged at 2.
TASKS = {
    "lift": ("bimanual_viperx_transfer_cube.xml", TransferCubeTask),
    "transfer_cube": ("bimanual_viperx_transfer_cube.xml", TransferCubeTask),
    "insertion": ("bimanual_viperx_insertion.xml", InsertionTask),
}
# The arms' joints in gym-aloha's order, fingers included: qpos[0:16] of both scenes.
ARM_QPOS = 16


def assets_hash():
    digest = hashlib.sha256()
    for path in sorted(ASSETS.iterdir()):
        if path.is_file():
            digest.update(path.name.encode())
            digest.update(path.read_bytes())
    return digest.hexdigest()


class World:
    def __init__(self):
        self.task_name = None
        self.physics = None
        self.task = None
        self.renderers = {}
        self.gains = None

    def load(self, task):
        if task not in TASKS:
            raise ValueError(f"unknown task {task!r}: expected one of {sorted(TASKS)}")
        if task == self.task_name:
            return
        scene, cls = TASKS[task]
        self.close_renderers()
        self.physics = dm_mujoco.Physics.from_xml_path(str(ASSETS / scene))
        self.task = cls()
        self.task_name = task
        m = self.model
        self.gains = (m.actuator_gainprm[:, 0].copy(), m.actuator_biasprm[:, 1].copy())

    @property
    def model(self):
        return self.physics.model.ptr

    @property
    def data(self):
        return self.physics.data.ptr

    def reset(self, task, seed):
        self.load(task)
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.qpos[:ARM_QPOS] = aloha_constants.START_ARM_POSE
        d.ctrl[:] = aloha_constants.START_ARM_POSE
        if task == "insertion":
            peg, socket = sample_insertion_pose(seed)
            d.qpos[ARM_QPOS : ARM_QPOS + 7] = peg
            d.qpos[ARM_QPOS + 7 : ARM_QPOS + 14] = socket
        else:
            d.qpos[ARM_QPOS : ARM_QPOS + 7] = sample_box_pose(seed)
        mujoco.mj_forward(m, d)
        return {"objects": self.objects(), "state": self.state()}

    def objects(self):
        d = self.data
        poses = {}
        for j in range(self.model.njnt):
            if self.model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                adr = self.model.jnt_qposadr[j]
                body = self.model.body(self.model.jnt_bodyid[j]).name
                poses[body] = [float(v) for v in d.qpos[adr : adr + 7]]
        return poses

    def step(self, ctrl, hold, n):
        m, d = self.model, self.data
        if len(ctrl) != m.nu or len(hold) != m.nu:
            raise ValueError(f"ctrl and hold need {m.nu} entries each")
        gain, bias = self.gains
        on = np.asarray(hold, dtype=bool)
        m.actuator_gainprm[:, 0] = np.where(on, gain, 0.0)
        m.actuator_biasprm[:, 1] = np.where(on, bias, 0.0)
        d.ctrl[:] = ctrl
        for _ in range(int(n)):
            mujoco.mj_step(m, d)
        return self.state()

    def state(self):
        d = self.data
        reward = int(self.task.get_reward(self.physics))
        return {
            "time": float(d.time),
            "qpos": [float(v) for v in d.qpos[:ARM_QPOS]],
            "qpos_all": [float(v) for v in d.qpos],
            "qvel": [float(v) for v in d.qvel[:ARM_QPOS]],
            "force": [float(v) for v in d.actuator_force],
            "reward": reward,
            "max_reward": int(self.task.max_reward),
            "objects": self.objects(),
            "contacts": self.gripper_contacts(),
        }

    def gripper_contacts(self):
        """Per arm, whether a finger touches an object that is not part of an arm."""
        m, d = self.model, self.data
        touching = {"left": False, "right": False}
        for i in range(d.ncon):
            names = (m.geom(d.contact[i].geom1).name, m.geom(d.contact[i].geom2).name)
            for side in touching:
                finger = f"vx300s_{side}/10_"
                for a, b in (names, names[::-1]):
                    if a.startswith(finger) and not b.startswith("vx300s_") and b != "table":
                        touching[side] = True
        return touching

    def renderer(self, height, width):
        key = (height, width)
        if key not in self.renderers:
            r = mujoco.Renderer(self.model, height, width)
            for flag in (
                mujoco.mjtRndFlag.mjRND_SHADOW,
                mujoco.mjtRndFlag.mjRND_REFLECTION,
                mujoco.mjtRndFlag.mjRND_SKYBOX,
            ):
                r.scene.flags[flag] = 0
            self.renderers[key] = r
        return self.renderers[key]

    def render(self, height, width, cameras):
        m, d = self.model, self.data
        r = self.renderer(int(height), int(width))
        frames = []
        models = []
        for name in cameras:
            cam = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, name)
            if cam < 0:
                raise ValueError(f"no camera {name!r} in the scene")
            r.update_scene(d, camera=name)
            for flag in (
                mujoco.mjtRndFlag.mjRND_SHADOW,
                mujoco.mjtRndFlag.mjRND_REFLECTION,
                mujoco.mjtRndFlag.mjRND_SKYBOX,
            ):
                r.scene.flags[flag] = 0
            frames.append(r.render())
            models.append(
                {
                    "name": name,
                    "fovy_deg": float(m.cam_fovy[cam]),
                    "pos": [float(v) for v in d.cam_xpos[cam]],
                    "xmat": [float(v) for v in d.cam_xmat[cam]],
                }
            )
        pixels = np.ascontiguousarray(np.stack(frames), dtype=np.uint8).tobytes()
        return {"time": float(d.time), "cameras": models, "bytes": len(pixels)}, pixels

    def pose(self, qpos, bodies):
        m, d = self.model, self.data
        if len(qpos) != ARM_QPOS:
            raise ValueError(f"pose needs {ARM_QPOS} arm qpos")
        d.qpos[:ARM_QPOS] = qpos
        mujoco.mj_kinematics(m, d)
        mujoco.mj_camlight(m, d)
        out = {}
        for name in bodies:
            b = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)
            if b < 0:
                raise ValueError(f"no body {name!r} in the scene")
            out[name] = {"pos": [float(v) for v in d.xpos[b]], "xmat": [float(v) for v in d.xmat[b]]}
        return {"bodies": out}

    def show(self, qpos_all, time):
        m, d = self.model, self.data
        if len(qpos_all) != m.nq:
            raise ValueError(f"show needs {m.nq} qpos")
        d.qpos[:] = qpos_all
        d.time = time
        mujoco.mj_forward(m, d)
        return {"time": float(d.time)}

    def close_renderers(self):
        for r in self.renderers.values():
            r.close()
        self.renderers = {}


def read_message(stream):
    head = stream.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    body = stream.read(n)
    if len(body) < n:
        return None
    return body


def write_message(stream, payload):
    stream.write(struct.pack("<I", len(payload)))
    stream.write(payload)


def main():
    inp = sys.stdin.buffer
    out = sys.stdout.buffer
    # Anything a library prints must not corrupt the protocol.
    sys.stdout = sys.stderr
    world = World()
    while True:
        raw = read_message(inp)
        if raw is None:
            break
        extra = None
        try:
            req = json.loads(raw)
            op = req.get("op")
            if op == "hello":
                reply = {
                    "mujoco": mujoco.__version__,
                    "gym_aloha": GYM_ALOHA_VERSION,
                    "assets_sha256": assets_hash(),
                    "tasks": sorted(TASKS),
                }
            elif op == "reset":
                reply = world.reset(req["task"], int(req["seed"]))
                reply["timestep"] = float(world.model.opt.timestep)
            elif op == "step":
                reply = world.step(req["ctrl"], req["hold"], req.get("n", 1))
            elif op == "render":
                reply, extra = world.render(req["height"], req["width"], req["cameras"])
            elif op == "show":
                reply = world.show(req["qpos_all"], float(req["time"]))
            elif op == "pose":
                reply = world.pose(req["qpos"], req["bodies"])
            elif op == "bye":
                write_message(out, b'{"bye": true}')
                out.flush()
                break
            else:
                reply = {"error": f"unknown op {op!r}"}
        except Exception as e:  # a bad request is answered, not fatal
            reply = {"error": f"{type(e).__name__}: {e}"}
            extra = None
        write_message(out, json.dumps(reply).encode())
        if extra is not None:
            write_message(out, extra)
        out.flush()
    world.close_renderers()


if __name__ == "__main__":
    main()
