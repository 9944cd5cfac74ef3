"""The official ROBOTIS DynamixelSDK (PyPI `dynamixel-sdk`) against one of the world's
buses (real-time clock): run by tests/world.rs as `python world_sdk_client.py PORT GOALS`,
GOALS being `id:pulses,...` for the primaries. Exits non-zero on the first mismatch."""

import sys
import time

from dynamixel_sdk import COMM_SUCCESS, GroupBulkRead, GroupSyncRead, GroupSyncWrite, PacketHandler, PortHandler

XM540_W270, XM430_W350 = 1120, 1020
ADDR_TORQUE_ENABLE, ADDR_GOAL_POSITION, ADDR_PRESENT_POSITION = 64, 116, 132
# The physics pulls (gravity, soft wrist gains): goals are reached to within this.
TOLERANCE = 40


def check(condition, what):
    if not condition:
        print(f"FAIL: {what}")
        sys.exit(1)
    print(f"ok: {what}")


def signed(v):
    return v - (1 << 32) if v >= 1 << 31 else v


def main(path, goals_arg):
    goals = {int(i): int(p) for i, p in (g.split(":") for g in goals_arg.split(","))}
    port = PortHandler(path)
    packets = PacketHandler(2.0)
    check(port.openPort(), "open the world's bus")
    check(port.setBaudRate(1_000_000), "set 1 Mbps")
    model, result, error = packets.ping(port, 1)
    check((model, result, error) == (XM540_W270, COMM_SUCCESS, 0), f"ping ID 1 -> {model}")
    found, result = packets.broadcastPing(port)
    check(result == COMM_SUCCESS and sorted(found) == list(range(1, 10)), f"broadcast ping {sorted(found)}")
    check(found[9][0] == XM430_W350, "the gripper is an XM430-W350")

    for dxl_id in goals:
        result, error = packets.write1ByteTxRx(port, dxl_id, ADDR_TORQUE_ENABLE, 1)
        check((result, error) == (COMM_SUCCESS, 0), f"torque on ID {dxl_id}")
    sync_write = GroupSyncWrite(port, packets, ADDR_GOAL_POSITION, 4)
    for dxl_id, goal in goals.items():
        sync_write.addParam(dxl_id, list(goal.to_bytes(4, "little")))
    check(sync_write.txPacket() == COMM_SUCCESS, "sync write goals")
    time.sleep(1.5)

    sync_read = GroupSyncRead(port, packets, ADDR_PRESENT_POSITION, 4)
    for dxl_id in goals:
        sync_read.addParam(dxl_id)
    check(sync_read.txRxPacket() == COMM_SUCCESS, "sync read present positions")
    at = {i: signed(sync_read.getData(i, ADDR_PRESENT_POSITION, 4)) for i in goals}
    arm = {i: g for i, g in goals.items() if i != 9}
    check(all(abs(at[i] - g) <= TOLERANCE for i, g in arm.items()), f"the joints reached their goals: {at} vs {goals}")
    check(sync_read.fastSyncRead() == COMM_SUCCESS, "fast sync read")

    shadow, result, _ = packets.read4ByteTxRx(port, 3, ADDR_PRESENT_POSITION)
    check(result == COMM_SUCCESS and abs(signed(shadow) - at[2]) <= 2, f"the shoulder shadow reports its joint: {signed(shadow)} vs {at[2]}")
    bulk = GroupBulkRead(port, packets)
    bulk.addParam(1, ADDR_PRESENT_POSITION, 4)
    bulk.addParam(9, ADDR_TORQUE_ENABLE, 1)
    check(bulk.txRxPacket() == COMM_SUCCESS, "bulk read")
    check(bulk.getData(9, ADDR_TORQUE_ENABLE, 1) == 1, "bulk read of the gripper's torque")
    port.closePort()
    print("all checks passed")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
