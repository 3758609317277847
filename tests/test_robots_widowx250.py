"""The WidowX 250 hardware robot, tested up to the serial bus.

LeRobot's real ``DynamixelMotorsBus`` runs unchanged (addresses, byte packing, sign encoding,
calibration registers, sync read/write); underneath it, instead of ``dynamixel_sdk`` and a serial
port, a simulated Dynamixel X bus keeps a control table per servo. The simulation models what the
robot code relies on: model numbers answered to pings, register reads/writes, Goal_Position ->
Present_Position when torque is on, and Secondary_ID (a servo also executes writes addressed to its
secondary ID, without answering). Nothing here proves the real servos behave so; see docs/robots.md.
"""

from __future__ import annotations

import math
import types

import numpy as np
import pytest

from lerobot_prefpi.envs.widowx import constants as C

COMM_SUCCESS, COMM_RX_TIMEOUT = 0, -3001
MODEL_NUMBERS = {"xm430-w350": 1020, "xl430-w250": 1060}


class SimServo:
    def __init__(self, id_: int, model_number: int):
        self.mem = bytearray(147)
        self.put(0, 2, model_number)
        self.put(7, 1, id_)
        self.put(8, 1, 3)  # 1 Mbps
        self.put(12, 1, 255)  # Secondary_ID off
        self.put(48, 4, 4095)
        self.put(132, 4, 2048)

    def get(self, addr, n):
        return int.from_bytes(self.mem[addr:addr + n], "little")

    def put(self, addr, n, value):
        self.mem[addr:addr + n] = int(value % (1 << (8 * n))).to_bytes(n, "little")
        if addr == 116 and self.get(64, 1) == 1:  # Goal_Position with torque on: the servo gets there
            self.mem[132:136] = self.mem[116:120]


class SimBus:
    """The servos on one serial line, addressed by ID (and Secondary_ID for writes)."""

    def __init__(self, layout: dict[int, str]):
        self.servos = {id_: SimServo(id_, MODEL_NUMBERS[model]) for id_, model in layout.items()}
        self.writes: list[tuple[int, int, int]] = []  # (id, addr, value) as sent on the wire

    def targets(self, id_):
        return [s for sid, s in self.servos.items() if sid == id_ or s.get(12, 1) == id_]

    def write(self, id_, addr, n, value):
        self.writes.append((id_, addr, value))
        for s in self.targets(id_):
            s.put(addr, n, value)


def make_fake_sdk(bus: SimBus) -> types.ModuleType:
    def join(data):
        return sum(int(b) << (8 * i) for i, b in enumerate(data))

    class PortHandler:
        def __init__(self, port):
            self.port, self.is_open, self.is_using, self.baudrate = port, False, False, 1_000_000

        def openPort(self):
            self.is_open = True
            return True

        def closePort(self):
            self.is_open = False

        def clearPort(self):
            pass

        def setPacketTimeoutMillis(self, ms):
            pass

        def setBaudRate(self, b):
            self.baudrate = b
            return True

        def getBaudRate(self):
            return self.baudrate

    class PacketHandler:
        def __init__(self, protocol):
            assert protocol == 2.0

        def ping(self, port, id_):
            s = bus.servos.get(id_)
            return (s.get(0, 2), COMM_SUCCESS, 0) if s else (0, COMM_RX_TIMEOUT, 0)

        def broadcastPing(self, port):
            return {i: [s.get(0, 2), 0] for i, s in bus.servos.items()}, COMM_SUCCESS

        def _read(self, id_, addr, n):
            s = bus.servos.get(id_)
            return (s.get(addr, n), COMM_SUCCESS, 0) if s else (0, COMM_RX_TIMEOUT, 0)

        def read1ByteTxRx(self, port, id_, addr):
            return self._read(id_, addr, 1)

        def read2ByteTxRx(self, port, id_, addr):
            return self._read(id_, addr, 2)

        def read4ByteTxRx(self, port, id_, addr):
            return self._read(id_, addr, 4)

        def writeTxRx(self, port, id_, addr, n, data):
            if id_ not in bus.servos:
                return COMM_RX_TIMEOUT, 0
            bus.write(id_, addr, n, join(data))
            return COMM_SUCCESS, 0

        def getTxRxResult(self, comm):
            return f"comm {comm}"

        def getRxPacketError(self, err):
            return f"error {err}"

    class GroupSyncRead:
        def __init__(self, port, ph, start, length):
            self.start_address, self.data_length, self.ids = start, length, []

        def clearParam(self):
            self.ids = []

        def addParam(self, id_):
            self.ids.append(id_)
            return True

        def txRxPacket(self):
            return COMM_SUCCESS if all(i in bus.servos for i in self.ids) else COMM_RX_TIMEOUT

        def getData(self, id_, addr, n):
            return bus.servos[id_].get(addr, n)

    class GroupSyncWrite:
        def __init__(self, port, ph, start, length):
            self.start_address, self.data_length, self.params = start, length, {}

        def clearParam(self):
            self.params = {}

        def addParam(self, id_, data):
            self.params[id_] = join(data)
            return True

        def txPacket(self):
            for id_, value in self.params.items():
                bus.write(id_, self.start_address, self.data_length, value)
            return COMM_SUCCESS

    sdk = types.ModuleType("dynamixel_sdk")
    sdk.PortHandler, sdk.PacketHandler = PortHandler, PacketHandler
    sdk.GroupSyncRead, sdk.GroupSyncWrite = GroupSyncRead, GroupSyncWrite
    sdk.COMM_SUCCESS = COMM_SUCCESS
    sdk.DXL_LOBYTE = lambda v: v & 0xFF
    sdk.DXL_HIBYTE = lambda v: (v >> 8) & 0xFF
    sdk.DXL_LOWORD = lambda v: v & 0xFFFF
    sdk.DXL_HIWORD = lambda v: (v >> 16) & 0xFFFF
    return sdk


@pytest.fixture
def sim_bus(monkeypatch):
    import lerobot.motors.dynamixel.dynamixel as dxl_mod
    import lerobot.motors.motors_bus as bus_mod

    from lerobot_prefpi.robots.widowx250 import MOTORS

    bus = SimBus({id_: model for id_, model in MOTORS.values()})
    monkeypatch.setattr(dxl_mod, "dxl", make_fake_sdk(bus))
    monkeypatch.setattr(dxl_mod, "require_package", lambda *a, **k: None)
    monkeypatch.setattr(bus_mod, "require_package", lambda *a, **k: None)
    # stand-ins for the optional deps of lerobot[dynamixel] (pyserial, deepdiff) the bus touches
    monkeypatch.setattr(bus_mod, "DeepDiff", lambda a, b: a != b)
    monkeypatch.setattr(bus_mod, "serial", types.SimpleNamespace(SerialException=OSError))
    return bus


@pytest.fixture
def robot(sim_bus, tmp_path, monkeypatch):
    from lerobot_prefpi.robots.config_widowx250 import WidowX250Config
    from lerobot_prefpi.robots.widowx250 import MOTORS, WidowX250

    # the operator closes, then opens the gripper while calibration waits for ENTER
    prompts = []

    def operator(msg=""):
        prompts.append(msg)
        sim_bus.servos[MOTORS["gripper"][0]].put(132, 4, 1400 if "CLOSED" in msg else 2600)
        return ""

    monkeypatch.setattr("builtins.input", operator)
    r = WidowX250(WidowX250Config(port="/dev/ttyDXL", id="test", calibration_dir=tmp_path))
    r.prompts = prompts
    yield r
    if r.is_connected:
        r.disconnect()


def test_config_is_registered_and_factory_finds_the_robot(sim_bus, tmp_path):
    from lerobot.robots import RobotConfig, make_robot_from_config

    from lerobot_prefpi.robots.widowx250 import WidowX250

    cls = RobotConfig.get_choice_class("prefpi_widowx250")
    robot = make_robot_from_config(cls(port="/dev/ttyDXL", calibration_dir=tmp_path))
    assert isinstance(robot, WidowX250)
    with pytest.raises(ValueError, match="baudrate"):
        cls(port="/dev/ttyDXL", baudrate=57_600)


def test_bus_layout_matches_interbotix_wx250s(robot):
    bus = robot.bus
    ids = {name: m.id for name, m in bus.motors.items()}
    assert ids == {"waist": 1, "shoulder": 2, "shoulder_shadow": 3, "elbow": 4, "elbow_shadow": 5,
                   "forearm_roll": 6, "wrist_angle": 7, "wrist_rotate": 8, "gripper": 9}
    assert type(bus).__name__ == "DynamixelMotorsBus" and bus.default_baudrate == 1_000_000
    assert list(robot.action_features) == [f"{j}.pos" for j in C.JOINT_NAMES]
    assert list(robot.observation_features) == [f"{j}.pos" for j in C.JOINT_NAMES]


def test_connect_calibrates_and_configures_the_servos(robot, sim_bus):
    robot.connect()
    assert robot.is_connected and robot.is_calibrated
    assert any("CLOSED" in p for p in robot.prompts) and robot.calibration_fpath.is_file()
    s = sim_bus.servos
    assert s[3].get(12, 1) == 2 and s[5].get(12, 1) == 4, "shadows must listen to their master's ID"
    assert s[3].get(10, 1) == 1 and s[5].get(10, 1) == 1 and s[2].get(10, 1) == 0  # Drive_Mode
    assert all(s[i].get(11, 1) == 3 for i in s), "all servos in position mode"
    assert all(s[i].get(64, 1) == 1 for i in s), "torque enabled after configure"
    assert s[9].get(36, 2) == robot.config.gripper_pwm_limit
    lo, hi = C.ARM_JOINT_LIMITS["shoulder"]
    assert s[2].get(52, 4) == round(2048 + lo * 4096 / (2 * math.pi))  # Min_Position_Limit
    assert s[2].get(48, 4) == round(2048 + hi * 4096 / (2 * math.pi))  # Max_Position_Limit


def test_second_connect_reuses_the_calibration_file(robot, sim_bus, tmp_path, monkeypatch):
    from lerobot_prefpi.robots.config_widowx250 import WidowX250Config
    from lerobot_prefpi.robots.widowx250 import WidowX250

    robot.connect()
    robot.disconnect()
    monkeypatch.setattr("builtins.input", lambda msg="": pytest.fail(f"unexpected prompt {msg!r}"))
    again = WidowX250(WidowX250Config(port="/dev/ttyDXL", id="test", calibration_dir=tmp_path))
    again.connect()
    assert again.is_calibrated and again.calibration["gripper"].range_max == 2600
    again.disconnect()


def test_actions_in_sim_units_reach_the_servos_as_ticks(robot, sim_bus):
    robot.connect()
    robot.config.max_relative_target = None
    goal = {"waist.pos": 0.5, "shoulder.pos": -0.3, "elbow.pos": 0.4, "forearm_roll.pos": 0.0,
            "wrist_angle.pos": math.pi / 2, "wrist_rotate.pos": -1.0, "gripper.pos": 0.25}
    sim_bus.writes.clear()
    sent = robot.send_action(goal)
    assert sent == pytest.approx(goal)
    goal_writes = {id_: v for id_, addr, v in sim_bus.writes if addr == 116}
    assert sorted(goal_writes) == [1, 2, 4, 6, 7, 8, 9], "goals go to the 7 primaries only"
    assert goal_writes[7] == 3072  # pi/2
    assert goal_writes[1] == round(2048 + 0.5 * 4096 / (2 * math.pi))
    assert goal_writes[9] == round(1400 + 0.25 * 1200)
    # the shadows follow their masters through Secondary_ID
    assert sim_bus.servos[3].get(116, 4) == sim_bus.servos[2].get(116, 4)
    assert sim_bus.servos[5].get(116, 4) == sim_bus.servos[4].get(116, 4)
    obs = robot.get_observation()
    for k, v in goal.items():
        assert obs[k] == pytest.approx(v, abs=2 * math.pi / 4096 + 1e-3), k
    assert robot.shadow_mismatch() == {"shoulder_shadow": 0.0, "elbow_shadow": 0.0}


def test_goals_are_clipped_to_limits_and_relative_cap(robot, sim_bus):
    robot.connect()
    home = dict.fromkeys(robot.action_features, 0.0)
    robot.config.max_relative_target = None
    robot.send_action(home)
    robot.config.max_relative_target = 0.2
    sent = robot.send_action(home | {"waist.pos": 1.0, "elbow.pos": -5.0, "gripper.pos": 3.0})
    assert sent["waist.pos"] == pytest.approx(0.2, abs=2e-3)
    assert sent["elbow.pos"] == pytest.approx(-0.2, abs=2e-3)
    assert sent["gripper.pos"] == 1.0
    robot.config.max_relative_target = None
    sent = robot.send_action(home | {"elbow.pos": -5.0})
    assert sent["elbow.pos"] == pytest.approx(C.ARM_JOINT_LIMITS["elbow"][0])
    with pytest.raises(ValueError, match="lacks"):
        robot.send_action({"waist.pos": 0.0})
    with pytest.raises(ValueError, match="non-finite"):
        robot.send_action(home | {"wrist_angle.pos": float("nan")})


def test_binary_gripper_sends_open_or_closed(robot, sim_bus):
    robot.connect()
    robot.config.max_relative_target = None
    home = dict.fromkeys(robot.action_features, 0.0)
    assert robot.send_action(home | {"gripper.pos": 0.8})["gripper.pos"] == pytest.approx(0.8)  # default: linear
    robot.config.binary_gripper = True
    for g, want, ticks in ((0.8, 1.0, 2600), (0.5, 1.0, 2600), (0.3, 0.0, 1400)):
        sim_bus.writes.clear()
        assert robot.send_action(home | {"gripper.pos": g})["gripper.pos"] == want
        assert {id_: v for id_, addr, v in sim_bus.writes if addr == 116}[9] == ticks


def test_missing_servo_fails_connect_with_its_id(robot, sim_bus):
    del sim_bus.servos[5]
    with pytest.raises(RuntimeError, match="5"):
        robot.connect()


def test_robot_target_drives_the_hardware_robot_over_the_bus(robot, sim_bus):
    from lerobot_prefpi.steering.targets import RobotTarget

    resets, marks = [], []
    target = RobotTarget(robot, task=C.TASK, fps=10, max_steps=3, realtime=False,
                         reset_fn=lambda t: resets.append(t.task),
                         success_fn=lambda infos: marks.append(len(infos)) or True)
    robot.config.max_relative_target = None
    obs, info = target.reset()
    assert resets == [C.TASK] and obs["agent_pos"].shape == (7,)
    infos = [info]
    a = np.array([0.1, -0.2, 0.3, 0.0, 0.5, 0.0, 0.8], np.float32)
    for k in range(3):
        obs, _, term, trunc, info = target.step(a)
        infos.append(info)
    assert trunc and not term
    np.testing.assert_allclose(obs["agent_pos"], a, atol=2e-3)
    assert target.episode_success(infos) is True and marks == [4]
    assert target.episode_metrics(infos) == {"episode_time": pytest.approx(0.3), "episode_length": 3.0}
    target.close()
    assert not robot.is_connected
