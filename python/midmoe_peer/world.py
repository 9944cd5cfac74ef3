"""The simulated world, reached only through the robot's interfaces (docs/world.md).

- `WorldProcess` starts `midmoe-world-bin world ... --clock lockstep` for one episode and
  reads the bus ptys and the socket off its standard output.
- `WorldSocket` speaks the socket protocol: a little-endian u32 length, then that many bytes
  (JSON requests and headers; the frames as one raw message after their header).
- `ArmBus` is one arm on its Dynamixel Protocol 2.0 bus, through the official DynamixelSDK:
  bring-up as `runtime::system::bus::ArmBus::bring_up` (ping every servo, read, write the
  present position as the goal, torque on), then per cycle Sync Write of Goal Position and
  Sync Read of Present Position. The runtime reads with Fast Sync Read (one reply for all
  servos); the values are the same, and the SDK's plain Sync Read is the sturdier client.
"""
from __future__ import annotations

import json
import os
import socket
import struct
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .joints import (ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION, ADDR_TORQUE_ENABLE, ALL_IDS,
                     ALOHA_JOINTS, PRIMARY_IDS)

_REPO = Path(__file__).resolve().parents[2]
#: The midmoe binary that serves the world: `$MIDMOE_BIN`, else the repository's release build.
DEFAULT_WORLD_BIN = os.environ.get("MIDMOE_BIN", str(_REPO / "target/release/midmoe"))
#: The world's Python, as `midmoe world` chooses it: `$MIDMOE_WORLD_PYTHON`, else the
#: repository's `target/world-venv` (scripts/world-venv.sh).
DEFAULT_WORLD_PYTHON = str(_REPO / "target/world-venv/bin/python")
#: Attempts per bring-up step (a reply lost to a busy host at start-up is not a dead servo).
SETUP_ATTEMPTS = 5
#: Attempts per cycle's state read: the runtime's driver retries a failed transaction once.
READ_ATTEMPTS = 2


class WorldError(RuntimeError):
    """The world could not be started, reached or understood; the text says which."""


class WorldProcess:
    """One lockstep world of one episode, as a child process (ended by `close`)."""

    def __init__(self, task: str, seed: int, records: Path, socket_path: Path,
                 camera_size: tuple[int, int] = (96, 128), world_bin: str = DEFAULT_WORLD_BIN,
                 world_python: str | None = None, start_timeout_s: float = 120.0):
        records.mkdir(parents=True, exist_ok=True)
        if socket_path.exists():
            socket_path.unlink()
        env = dict(os.environ)
        env["MIDMOE_WORLD_PYTHON"] = world_python or env.get("MIDMOE_WORLD_PYTHON",
                                                             DEFAULT_WORLD_PYTHON)
        self.stderr_path = records / f".world_seed{seed}.stderr"
        self._stderr = open(self.stderr_path, "wb")
        cmd = [world_bin, "world", "--task", task, "--seed", str(seed), "--episodes", "1",
               "--clock", "lockstep", "--camera-size", f"{camera_size[0]}x{camera_size[1]}",
               "--socket", str(socket_path), "--records", str(records)]
        try:
            self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=self._stderr,
                                         env=env, text=True)
        except OSError as e:
            raise WorldError(f"cannot start the world {world_bin}: {e}") from e
        self.buses: list[str] = []
        self.socket_path: str | None = None
        deadline = time.monotonic() + start_timeout_s
        while len(self.buses) < 2 or self.socket_path is None:
            line = self.proc.stdout.readline()
            if not line:
                self.close()
                raise WorldError(f"the world exited before announcing its buses and socket "
                                 f"(status {self.proc.returncode}); its stderr: "
                                 f"{self._stderr_tail()}")
            if line.startswith(("left bus:", "right bus:")):
                self.buses.append(line.split(":", 1)[1].strip())
            elif line.startswith("cameras: world:"):
                self.socket_path = line.split("world:", 1)[1].strip()
            if time.monotonic() > deadline:
                self.close()
                raise WorldError(f"the world did not announce itself in {start_timeout_s} s")
        self.summary: list[str] = []

    def _stderr_tail(self) -> str:
        try:
            return self.stderr_path.read_text(errors="replace")[-2000:]
        except OSError:
            return "(unreadable)"

    def wait(self, timeout_s: float = 60.0) -> int | None:
        """Waits for the world to exit on its own (after its episode); its summary lines kept."""
        try:
            out, _ = self.proc.communicate(timeout=timeout_s)
            self.summary = [l for l in (out or "").splitlines() if l.strip()]
        except subprocess.TimeoutExpired:
            return None
        return self.proc.returncode

    def close(self) -> None:
        """Ends the world if it is still running (this process's own child, by its pid)."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._stderr.close()
        try:
            self.stderr_path.unlink()
        except OSError:
            pass


class WorldSocket:
    """A client of the world's socket: hello, frames, advance, end_episode."""

    def __init__(self, path: str, connect_timeout_s: float = 30.0):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                self.sock.connect(path)
                break
            except OSError as e:
                if time.monotonic() > deadline:
                    raise WorldError(f"cannot reach the world at {path}: {e}") from e
                time.sleep(0.05)
        self.render_s = 0.0
        self.frame_sets = 0

    def _send(self, obj: dict) -> None:
        payload = json.dumps(obj, separators=(",", ":")).encode()
        self.sock.sendall(struct.pack("<I", len(payload)) + payload)

    def _recv_exact(self, n: int) -> bytearray:
        buf = bytearray(n)
        view, got = memoryview(buf), 0
        while got < n:
            k = self.sock.recv_into(view[got:], n - got)
            if k == 0:
                raise WorldError("the world closed the connection")
            got += k
        return buf

    def _recv(self) -> bytearray:
        (n,) = struct.unpack("<I", self._recv_exact(4))
        return self._recv_exact(n)

    def _call(self, obj: dict) -> dict:
        self._send(obj)
        reply = json.loads(self._recv())
        if "error" in reply:
            raise WorldError(f"the world refused {obj['op']}: {reply['error']}")
        return reply

    def hello(self) -> dict:
        return self._call({"op": "hello"})

    def frames(self) -> tuple[dict, list[np.ndarray]]:
        """Renders the four cameras now: (header, [H, W, 3] uint8 per camera, header order)."""
        t0 = time.perf_counter()
        header = self._call({"op": "frames"})
        pixels = self._recv()
        self.render_s += time.perf_counter() - t0
        self.frame_sets += 1
        if len(pixels) != header["bytes"]:
            raise WorldError(f"{len(pixels)} frame bytes, the header said {header['bytes']}")
        h, w = header["height"], header["width"]
        # A bytearray: the frames are writable arrays, as torch.from_numpy wants them.
        all_frames = np.frombuffer(pixels, dtype=np.uint8).reshape(len(header["cameras"]), h, w, 3)
        return header, [all_frames[i] for i in range(all_frames.shape[0])]

    def advance(self, to_ns: int) -> dict:
        """Lockstep: physics to world time `to_ns` (whole 2 ms steps); {time_ns, finished, ...}."""
        return self._call({"op": "advance", "to_ns": int(to_ns)})

    def end_episode(self) -> dict:
        return self._call({"op": "end_episode"})

    def close(self) -> None:
        self.sock.close()


@dataclass
class ArmState:
    """One bus cycle's read (`ArmStateMsg`): f32 values in action units, or failed."""

    positions: np.ndarray | None
    time_ns: int
    cmd_seq: int = 0


class ArmBus:
    """One follower arm on its world bus, through the DynamixelSDK."""

    def __init__(self, name: str, device: str, baud_rate: int = 1_000_000):
        from dynamixel_sdk import GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

        if not os.path.realpath(device).startswith("/dev/pts/"):
            raise WorldError(f"arm {name}: {device} is not a pseudo-terminal; the peer drives "
                             f"only the world's simulated buses")
        self.name = name
        self.port = PortHandler(device)
        if not self.port.openPort() or not self.port.setBaudRate(baud_rate):
            raise WorldError(f"arm {name}: cannot open {device} at {baud_rate} baud")
        self.ph = PacketHandler(2.0)
        self.reader = GroupSyncRead(self.port, self.ph, ADDR_PRESENT_POSITION, 4)
        for j in ALOHA_JOINTS:
            self.reader.addParam(j.id)
        self.goal_writer = GroupSyncWrite(self.port, self.ph, ADDR_GOAL_POSITION, 4)
        self.torque_writer = GroupSyncWrite(self.port, self.ph, ADDR_TORQUE_ENABLE, 1)
        self.writes = self.refused = self.failed_reads = 0
        self.torque_off_sent = False

    def bring_up(self) -> np.ndarray:
        """Ping every servo, read the arm, hold it there (goal = present), torque on."""
        for dxl_id in ALL_IDS:
            for attempt in range(SETUP_ATTEMPTS):
                _, comm, _ = self.ph.ping(self.port, dxl_id)
                if comm == 0:
                    break
            else:
                raise WorldError(f"arm {self.name}: servo {dxl_id} does not answer ping "
                                 f"({self.ph.getTxRxResult(comm)})")
        raw = None
        for attempt in range(SETUP_ATTEMPTS):
            raw = self.read_raw()
            if raw is not None:
                break
        if raw is None:
            raise WorldError(f"arm {self.name}: cannot read the start-up state")
        self._sync_write(self.goal_writer, [(j.id, p) for j, p in zip(ALOHA_JOINTS, raw)], 4)
        self._sync_write(self.torque_writer, [(i, 1) for i in PRIMARY_IDS], 1)
        return self._values(raw)

    def _sync_write(self, writer, entries, size: int) -> bool:
        writer.clearParam()
        for dxl_id, value in entries:
            writer.addParam(dxl_id, list(int(value).to_bytes(size, "little", signed=True)))
        return writer.txPacket() == 0

    def read_raw(self) -> list[int] | None:
        """Present Position of every joint's primary, pulses (signed), or None on a failed read."""
        for _ in range(READ_ATTEMPTS):
            if self.reader.txRxPacket() == 0:
                out = []
                for j in ALOHA_JOINTS:
                    if not self.reader.isAvailable(j.id, ADDR_PRESENT_POSITION, 4):
                        break
                    v = self.reader.getData(j.id, ADDR_PRESENT_POSITION, 4)
                    out.append(v - (1 << 32) if v >= 1 << 31 else v)
                else:
                    return out
        return None

    @staticmethod
    def _values(raw: list[int]) -> np.ndarray:
        return np.array([j.pulses_to_value(p) for j, p in zip(ALOHA_JOINTS, raw)], dtype=np.float32)

    def cycle(self, kind: str, goals: np.ndarray | None) -> np.ndarray | None:
        """One bus cycle (`ArmBus::cycle`): the goals written unless holding (a goal the arm
        refuses writes nothing this cycle), then the state read; f32 values or None."""
        if kind == "write":
            pulses = [j.goal_pulses(g) for j, g in zip(ALOHA_JOINTS, goals)]
            if any(p is None for p in pulses):
                self.refused += 1
            else:
                self._sync_write(self.goal_writer, list(zip(PRIMARY_IDS, pulses)), 4)
                self.writes += 1
        elif kind == "torque_off" and not self.torque_off_sent:
            self.torque_off_sent = self._sync_write(self.torque_writer,
                                                    [(i, 0) for i in PRIMARY_IDS], 1)
        raw = self.read_raw()
        if raw is None:
            self.failed_reads += 1
            return None
        return self._values(raw)

    def close(self) -> None:
        self.port.closePort()
