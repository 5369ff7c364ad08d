"""The pybullet UR10: model, velocity control, effort limits, timing, determinism,
sensing truth, contacts."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pybullet as pb
import pytest

from common import config
from common.config import ConfigError
from robot_iface.body_model import BODY_REGIONS, MATERIAL_SPRING_N_MM
from robot_iface.pybullet_arm import SimArm, resolved_urdf_text, ur10_urdf_path
from robot_iface.world import parse_scenario, quat_z_along

CFG = config.load()
Q0 = np.array(CFG.trajectory.waypoints[0])
SWEEP_Q = np.array([0.9, -1.6, 1.9, -1.871, -1.571, 0.0])


def scenario(*obstacles: dict, name: str = "test"):
    return parse_scenario({"name": name, "obstacles": list(obstacles)}, f"<{name}>")


def urdf_limits() -> dict[str, tuple[float, float]]:
    root = ET.parse(ur10_urdf_path()).getroot()
    out = {}
    for j in root.iter("joint"):
        if j.get("type") == "revolute":
            lim = j.find("limit")
            out[j.get("name")] = (float(lim.get("velocity")), float(lim.get("effort")))
    return out


@pytest.fixture
def arm():
    a = SimArm(CFG)
    yield a
    a.close()


def test_meshes_are_resolved_to_files_and_limits_come_from_the_urdf(arm):
    text = resolved_urdf_text(ur10_urdf_path())
    assert "package://" not in text
    meshes = [m.get("filename") for m in ET.fromstring(text).iter("mesh")]
    assert len(meshes) == 14 and all(m.startswith("/") for m in meshes)
    lim = urdf_limits()
    assert arm.joint_names == list(lim)
    assert np.allclose(arm.qd_max, [lim[n][0] for n in arm.joint_names])
    assert np.allclose(arm.effort_max, [lim[n][1] for n in arm.joint_names])
    # collision shapes came from the meshes: the forearm is about 0.57 m long
    lo, hi = pb.getAABB(arm.robot, arm.link_index["forearm_link"], physicsClientId=arm.client)
    assert 0.55 < max(np.subtract(hi, lo)) < 0.8


def test_one_tick_is_eight_physics_steps_of_one_millisecond(arm):
    assert arm.substeps == 8 and arm.dt == pytest.approx(0.008)
    params = pb.getPhysicsEngineParameters(physicsClientId=arm.client)
    assert params["fixedTimeStep"] == pytest.approx(0.001)
    qd = np.array([0.5, 0, 0, 0, 0, 0])
    arm.apply_velocity(qd)
    arm.step_tick()  # let the motor reach the speed
    q1 = arm.joint_positions()
    for _ in range(10):
        arm.step_tick()
    assert arm.physics_steps == 88 and arm.ticks == 11
    assert arm.time == pytest.approx(11 * 0.008)
    # the pan joint moved 10 ticks x 8 ms at 0.5 rad/s, not 10 x 1/240 s
    assert arm.joint_positions()[0] - q1[0] == pytest.approx(0.5 * 0.08, rel=1e-3)


def test_physics_rate_must_be_a_multiple_of_the_control_rate():
    cfg = config.load(overrides={"robot_iface": {"physics_hz": 1100}})
    with pytest.raises(ConfigError, match="robot_iface.physics_hz"):
        SimArm(cfg)


def test_velocity_tracking(arm):
    arm.reset(SWEEP_Q)
    qd = np.array([0.4, -0.3, 0.5, 0.8, -1.0, 1.5])
    arm.apply_velocity(qd)
    for _ in range(3):
        arm.step_tick()
    q_a = arm.joint_positions()
    for _ in range(25):
        arm.step_tick()
        assert np.allclose(arm.joint_velocities(), qd, atol=2e-3)
    assert np.allclose(arm.joint_positions() - q_a, qd * 25 * arm.dt, atol=2e-3)
    js = arm.joint_state(1.5)
    assert js["source"] == "pybullet" and js["t_meas"] == 1.5 and js["t_pub"] == 1.5
    assert np.allclose(js["q"], arm.joint_positions()) and len(js["qd"]) == 6


def test_zero_command_holds_the_arm_against_gravity(arm):
    arm.reset(SWEEP_Q)
    for _ in range(125):
        arm.step_tick()
    assert np.max(np.abs(arm.joint_positions() - SWEEP_Q)) < 1e-3
    tau = arm.joint_torques()
    assert abs(tau[1]) > 10.0  # the shoulder really carries the arm


def test_commands_are_clipped_to_the_joint_limits_and_bad_ones_raise(arm):
    arm.apply_velocity([10.0, 0, 0, 0, 0, -10.0])
    for _ in range(5):
        arm.step_tick()
    assert np.allclose(arm.joint_velocities()[[0, 5]], [2.16, -3.2], atol=1e-2)
    for bad in ([0.0] * 5, [float("nan")] + [0.0] * 5, [float("inf")] * 6):
        with pytest.raises(ValueError):
            arm.apply_velocity(bad)


def test_motor_torque_never_exceeds_the_urdf_effort_and_saturates_when_blocked():
    # a static metal block just ahead of the forearm when the shoulder pans positive
    sc = scenario({"name": "block", "material": "metal", "shape": "box",
                   "size": [0.3, 0.1, 0.3], "pos": [0.15, 0.26, 0.70]})
    with SimArm(CFG, sc) as arm:
        assert arm.min_gap("block") > 0.0
        arm.apply_velocity([1.0, 0, 0, 0, 0, 0])
        peak = np.zeros(6)
        for _ in range(60):
            arm.step_tick()
            tau = np.abs(arm.joint_torques())
            assert np.all(tau <= arm.effort_max * (1 + 1e-6))
            peak = np.maximum(peak, tau)
        assert peak[0] == pytest.approx(arm.effort_max[0], rel=1e-6)
        assert abs(arm.joint_velocities()[0]) < 0.05  # held by the block, not through it


def test_contacts_are_recorded_with_force_link_obstacle_and_material():
    sc = scenario({"name": "block", "material": "metal", "shape": "box",
                   "size": [0.3, 0.1, 0.3], "pos": [0.15, 0.26, 0.70]})
    with SimArm(CFG, sc) as arm:
        arm.apply_velocity([0.5, 0, 0, 0, 0, 0])
        seen = []
        for _ in range(40):
            arm.step_tick()
            seen.extend(arm.contacts())
        assert seen, "the arm never touched the block"
        c = max(seen, key=lambda c: c.normal_force_n)
        assert c.normal_force_n > 10.0
        assert c.obstacle == "block" and c.material == "metal"
        assert c.link in arm.link_index
        assert len(arm.contact_log) >= len({id(x) for x in seen}) > 0
        p = arm.contacts_payload(3.0)
        assert p["v"] == 1 and p["t_pub"] == 3.0 and p["contacts"]
        assert set(p["contacts"][0]) == {"link", "obstacle", "material", "normal_force_n",
                                         "position", "normal", "penetration_mm",
                                         "body_region", "arm_closing_m_s",
                                         "obstacle_closing_m_s"}
        # the contact point lies on the block's face
        pos = np.array(p["contacts"][0]["position"])
        assert 0.2 <= pos[1] <= 0.32


def test_no_obstacle_no_contact_and_the_arm_never_sees_itself(arm):
    for q in (Q0, SWEEP_Q, [0.3, -1.2, 2.4, -2.7, -1.571, 0.5], [0, -2.2, 2.6, -1.0, 1.571, 0]):
        arm.reset(q)
        arm.step_tick()
        assert arm.contacts() == []
        assert all(d is None and m == "none" for d, m in arm.sense())


def _facing_plate(arm: SimArm, board_index: int, distance: float, material: str,
                  thickness: float = 0.01) -> dict:
    pos, nrm = arm.sensor_poses()
    centre = pos[board_index] + nrm[board_index] * (distance + thickness / 2)
    q = quat_z_along(nrm[board_index])
    rpy = pb.getEulerFromQuaternion(q)
    return {"name": "plate", "material": material, "shape": "box",
            "size": [0.12, 0.12, thickness], "pos": centre.tolist(), "rpy": list(rpy)}


@pytest.mark.parametrize("board_index", range(len(CFG.boards)))
def test_plate_at_a_known_distance_is_reported_there_with_its_material(board_index):
    with SimArm(CFG, q0=SWEEP_Q) as probe:
        near = _facing_plate(probe, board_index, 0.085, "metal")
    with SimArm(CFG, scenario(near), q0=SWEEP_Q) as arm:
        d, mat = arm.sense()[board_index]
        assert mat == "metal"
        assert d == pytest.approx(0.085, abs=0.003)
        truth = arm.truth(7.0)
        bid = str(CFG.boards[board_index].id)
        assert truth["sensors"][bid]["material"] == "metal"
        assert truth["sensors"][bid]["distance_mm"] == pytest.approx(85.0, abs=3.0)


@pytest.mark.parametrize("distance, material", [(0.03, "human"), (0.15, "plastic"),
                                                (0.195, "metal")])
def test_distances_and_materials_up_to_the_range(distance, material):
    bi = 5  # forearm_py
    with SimArm(CFG, q0=SWEEP_Q) as probe:
        plate = _facing_plate(probe, bi, distance, material)
    with SimArm(CFG, scenario(plate), q0=SWEEP_Q) as arm:
        d, mat = arm.sense()[bi]
        assert mat == material and d == pytest.approx(distance, abs=0.003)


def test_nothing_is_reported_beyond_200_mm():
    bi = 5
    with SimArm(CFG, q0=SWEEP_Q) as probe:
        plate = _facing_plate(probe, bi, 0.21, "metal")
        plate["size"] = [0.6, 0.6, 0.01]  # wide: every ray of the cone would cross it
    with SimArm(CFG, scenario(plate), q0=SWEEP_Q) as arm:
        assert arm.sense()[bi] == (None, "none")
        t = arm.truth(0.0)
        assert t["sensors"][str(CFG.boards[bi].id)] == {"distance_mm": None, "material": "none"}
        assert set(t) == {"v", "seq", "t_pub", "sensors"}
        assert set(t["sensors"]) == {str(b.id) for b in CFG.boards}


def test_a_nearer_object_wins_and_its_material_is_reported():
    bi = 5
    with SimArm(CFG, q0=SWEEP_Q) as probe:
        far = _facing_plate(probe, bi, 0.15, "metal")
        near = _facing_plate(probe, bi, 0.06, "human")
        near["name"], near["size"] = "hand", [0.03, 0.03, 0.01]
    with SimArm(CFG, scenario(far, near), q0=SWEEP_Q) as arm:
        d, mat = arm.sense()[bi]
        assert mat == "human" and d == pytest.approx(0.06, abs=0.003)


def test_sensor_points_and_tcp_agree_with_the_controller_kinematics():
    from controller.kinematics import Kinematics

    kin = Kinematics(CFG)
    rng = np.random.default_rng(7)
    with SimArm(CFG) as arm:
        for _ in range(10):
            q = rng.uniform(-np.pi, np.pi, 6)
            arm.reset(q)
            kin.update(q)
            pos, nrm = arm.sensor_poses()
            assert np.max(np.linalg.norm(pos - kin.sensor_positions(), axis=1)) < 1e-3
            assert np.max(np.linalg.norm(nrm - kin.sensor_normals(), axis=1)) < 1e-6
            assert np.linalg.norm(arm.tcp_position() - kin.tcp_position()) < 1e-3


def test_tcp_speed_is_the_jacobian_speed():
    from controller.kinematics import Kinematics

    kin = Kinematics(CFG)
    with SimArm(CFG, q0=SWEEP_Q) as arm:
        qd = np.array([0.3, 0.2, -0.4, 0.1, 0.2, 0.0])
        arm.apply_velocity(qd)
        for _ in range(5):
            arm.step_tick()
        kin.update(arm.joint_positions())
        v = kin.tcp_jacobian() @ arm.joint_velocities()
        assert np.allclose(arm.tcp_velocity(), v, atol=1e-4)
        assert arm.tcp_speed() == pytest.approx(float(np.linalg.norm(v)), abs=1e-4)


def _run(arm: SimArm, k0: int, ticks: int) -> list:
    out = []
    for k in range(k0, k0 + ticks):
        arm.apply_velocity([0.5, 0.2 * np.sin(0.05 * k), -0.2 * np.sin(0.03 * k), 0.5, 0.0, 1.0])
        arm.step_tick()
        out.append((arm.joint_positions().tolist(), arm.joint_velocities().tolist(),
                    [(c.link, c.obstacle, c.normal_force_n) for c in arm.contacts()],
                    arm.sense()))
    return out


def test_two_runs_with_the_same_inputs_give_identical_states():
    obstacles = (
        {"name": "block", "material": "metal", "shape": "box", "size": [0.3, 0.1, 0.3],
         "pos": [0.15, 0.26, 0.70]},
        {"name": "hand", "material": "human", "shape": "human_arm", "motion": "touch",
         "pos": [0.6, -0.3, 0.6], "aim": True, "target": {"link": "wrist_3_link"},
         "speed_m_s": 0.8, "hold_s": 0.2},
    )
    a = SimArm(CFG, scenario(*obstacles))
    b = SimArm(CFG, scenario(*obstacles))
    try:
        # interleaved in one process: the two physics clients must not interfere
        ra, rb = [], []
        for i in range(6):
            ra += _run(a, 20 * i, 20)
            rb += _run(b, 20 * i, 20)
        assert ra == rb
        assert any(r[2] for r in ra), "the run should include contacts"
        a.reset(Q0)
        again = []
        for i in range(6):
            again += _run(a, 20 * i, 20)
        assert again == rb  # reset gives the same run again
    finally:
        a.close()
        b.close()


def test_unknown_board_link_or_tcp_frame_is_a_config_error():
    with pytest.raises(ConfigError, match=r"boards\[0\]\.link"):
        SimArm(config.loads(
            "boards: [{id: 1, link: elbow, position: [0, 0, 0], normal: [1, 0, 0]}]"))
    with pytest.raises(ConfigError, match="controller.tcp_frame"):
        SimArm(config.load(overrides={"controller": {"tcp_frame": "flange"}}))


def test_gui_without_a_display_is_a_clear_error_not_an_exit(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(RuntimeError, match="needs a display"):
        SimArm(CFG, gui=True)


# ---------------------------------------------------------------------------
# The compliant contact: converged in the physics step, the body model's stiffness, the
# arm's torque limits

PUSH_Q = [-0.5, -1.6, 1.9, -1.871, -1.571, 0.0]


def _push(physics_hz: int, material: str, speed: float, region: str | None = None,
          seconds: float = 1.2) -> tuple[SimArm, list[float]]:
    """Pan the shoulder at ``speed`` into a 5 cm sphere standing 0.25 rad ahead of the
    wrist; returns the (open) arm and the peak force of every tick."""
    cfg = config.load(None, {"robot_iface": {"physics_hz": physics_hz}})
    with SimArm(cfg, q0=PUSH_Q) as a0:
        a0.reset(np.array(PUSH_Q) + np.array([0.25, 0, 0, 0, 0, 0]))
        at = [float(x) for x in a0.link_position("wrist_2_link")]
    ob = {"name": "ob", "material": material, "shape": "sphere", "radius": 0.05, "pos": at}
    if region:
        ob["body_region"] = region
    arm = SimArm(cfg, scenario(ob), q0=PUSH_Q)
    forces = []
    for _ in range(int(round(seconds / arm.dt))):
        arm.apply_velocity([speed, 0, 0, 0, 0, 0])
        arm.step_tick()
        forces.append(max((c.normal_force_n for c in arm.contacts()), default=0.0))
    return arm, forces


@pytest.mark.parametrize("material,region,speed", [("human", "hand_fingers", 0.3),
                                                   ("human", "chest", 1.0),
                                                   ("metal", None, 0.3)])
def test_the_same_contact_gives_the_same_peak_force_at_1_2_and_4_khz(material, region, speed):
    peaks = []
    for hz in (1000, 2000, 4000):
        arm, forces = _push(hz, material, speed, region)
        arm.close()
        peaks.append(max(forces))
    assert peaks[0] > 50.0  # a real contact
    assert max(peaks) <= 1.1 * min(peaks), peaks


def test_a_pushing_arm_stalls_where_its_joint_torque_balances_the_contact_force():
    """Quasi-statically the contact force times its lever about the shoulder-pan axis is
    the pan joint's URDF effort (330 N m): the arm's limits set the force, not the step."""
    arm, forces = _push(1000, "human", 0.3, "hand_fingers", seconds=1.5)
    try:
        (c,) = arm.contacts()
        assert abs(arm.joint_velocities()[0]) < 0.01  # stalled
        f = c.normal_force_n * np.array(c.normal)
        r = np.array(c.position)  # the pan axis is the world z axis through the origin
        moment = float(np.cross(r, f)[2])
        assert abs(moment) == pytest.approx(arm.effort_max[0], rel=0.05)
        # and the penetration is the spring's: F / k of the hand (75 N/mm)
        k = 1000.0 * BODY_REGIONS["hand_fingers"].spring_n_mm
        assert c.penetration_m == pytest.approx(c.normal_force_n / k, rel=0.05)
    finally:
        arm.close()


def test_softer_body_regions_and_metal_give_the_depths_of_their_springs():
    depths = {}
    for material, region in (("human", "abdomen"), ("human", "hand_fingers"),
                             ("metal", None)):
        arm, _ = _push(1000, material, 0.3, region, seconds=1.5)
        (c,) = arm.contacts()
        depths[region or material] = (c.penetration_m, c.normal_force_n)
        arm.close()
    for name, k_n_mm in (("abdomen", 10.0), ("hand_fingers", 75.0),
                         ("metal", MATERIAL_SPRING_N_MM["metal"])):
        d, f = depths[name]
        assert d == pytest.approx(f / (1000.0 * k_n_mm), rel=0.05)
    assert depths["abdomen"][0] > depths["hand_fingers"][0] > depths["metal"][0]


def test_clearance_is_the_geometric_gap_to_the_nearest_link():
    """A plate facing a forearm board 85 mm away: the true clearance is at most the
    board's distance (the board is on the link's surface; another part may be nearer) and
    on the forearm; moving the plate 50 mm out along the normal adds 50 mm."""
    bi = 5  # forearm_py
    gaps = []
    for distance in (0.085, 0.135):
        with SimArm(CFG, q0=SWEEP_Q) as probe:
            plate = _facing_plate(probe, bi, distance, "metal")
        with SimArm(CFG, scenario(plate), q0=SWEEP_Q) as arm:
            d, link = arm.clearances()["plate"]
            assert link == CFG.boards[bi].link
            assert distance - 0.02 <= d <= distance + 1e-4
            gaps.append(d)
    assert gaps[1] - gaps[0] == pytest.approx(0.05, abs=1e-3)


def test_world_obstacles_payload_is_what_pybullet_collides_with():
    # The oracle: pybullet's own collision shapes and base poses of the obstacle bodies
    # (getCollisionShapeData: box full extents; cylinder and capsule (length, radius);
    # sphere radius; a compound's parts with their local frames).
    sc = scenario(
        {"name": "block", "material": "metal", "shape": "box", "size": [0.3, 0.1, 0.2],
         "pos": [0.5, 0.5, 0.5], "rpy": [0.0, 0.0, 0.3]},
        {"name": "hand", "material": "human", "shape": "human_arm", "pos": [0.6, -0.4, 0.5]},
        {"name": "cyl", "material": "plastic", "shape": "cylinder", "radius": 0.04,
         "length": 0.3, "pos": [0.2, -0.6, 0.5]},
        {"name": "ball", "material": "metal", "shape": "sphere", "radius": 0.05,
         "pos": [0.9, 0.0, 0.2]},
        {"name": "late", "material": "metal", "shape": "sphere", "radius": 0.05,
         "pos": [0.2, 0.6, 0.5], "appear_s": 5.0})
    with SimArm(CFG, sc) as arm:
        msg = arm.obstacles_payload(0.0)
        got = {o["name"]: o for o in msg["obstacles"]}
        assert set(got) == {"block", "hand", "cyl", "ball"}   # "late" is not there yet
        for body in arm.obstacle_ids:
            name = arm.name_of[body]
            if name == "late":
                continue
            o = got[name]
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=arm.client)
            assert np.allclose(o["position"], pos, atol=1e-5)
            assert np.allclose(o["orientation"], orn, atol=1e-6)
            shapes = pb.getCollisionShapeData(body, -1, physicsClientId=arm.client)
            parts = o.get("parts") or [{**o, "offset_m": [0.0, 0.0, 0.0]}]
            assert len(parts) == len(shapes)
            for part, sh in zip(parts, shapes, strict=True):
                geom, dims, local = sh[2], sh[3], sh[5]
                assert np.allclose(part["offset_m"], local, atol=1e-9)
                if geom == pb.GEOM_BOX:
                    assert part["shape"] == "box" and np.allclose(part["size_m"], dims)
                elif geom == pb.GEOM_SPHERE:
                    assert part["shape"] == "sphere"
                    assert part["radius_m"] == pytest.approx(dims[0])
                else:
                    assert (part["shape"], geom) in (("cylinder", pb.GEOM_CYLINDER),
                                                     ("capsule", pb.GEOM_CAPSULE))
                    assert (part["length_m"], part["radius_m"]) == pytest.approx(dims[:2])
        assert got["hand"]["material"] == "human" and got["block"]["motion"] == "static"


def test_who_closes_the_gap_the_arm_driving_into_a_static_block():
    # The oracle: a pure base rotation's rigid-body velocity, w z x (p - the base axis),
    # with w the measured pan rate (pybullet's joint state) on the tick the contact began.
    sc = scenario({"name": "block", "material": "metal", "shape": "box",
                   "size": [0.3, 0.1, 0.3], "pos": [0.15, 0.26, 0.70]})
    with SimArm(CFG, sc) as arm:
        arm.apply_velocity([0.5, 0, 0, 0, 0, 0])
        first, w = None, 0.0
        for _ in range(60):
            w = float(arm.joint_velocities()[0])   # before the tick that may touch
            arm.step_tick()
            if arm.contacts():
                first = arm.contacts()[0]
                break
        assert first is not None, "the arm never touched the block"
        axis = arm.link_position("shoulder_link")
        r = np.array(first.position) - axis
        v = np.cross([0.0, 0.0, w], r)
        expect = float(np.dot(v, -np.array(first.normal)))  # normal: block -> arm
        assert expect > 0.1
        assert first.arm_closing_m_s == pytest.approx(expect, rel=0.1)
        assert abs(first.obstacle_closing_m_s) < 1e-9


def test_who_closes_the_gap_a_scripted_block_moving_into_the_arm_at_rest():
    # the block slides at 0.2 m/s along -y into the still arm: the obstacle closes the gap
    sc = parse_scenario({"name": "push", "timing": "absolute", "obstacles": [
        {"name": "block", "material": "metal", "shape": "box", "size": [0.3, 0.1, 0.3],
         "motion": "waypoints", "waypoints": [{"t": 0.0, "pos": [0.15, 0.40, 0.70]},
                                              {"t": 2.0, "pos": [0.15, 0.00, 0.70]}]}]},
        "<push>")
    with SimArm(CFG, sc) as arm:
        arm.apply_velocity([0.0] * 6)
        first = None
        for _ in range(250):
            arm.step_tick()
            if arm.contacts():
                first = arm.contacts()[0]
                break
        assert first is not None, "the block never reached the arm"
        expect = float(np.dot([0.0, -0.2, 0.0], first.normal))  # normal: block -> arm
        assert expect > 0.1
        assert first.obstacle_closing_m_s == pytest.approx(expect, rel=0.05)
        assert abs(first.arm_closing_m_s) < 0.01


def test_an_obstacles_angular_velocity_from_two_poses():
    # The oracle: pybullet's own quaternion algebra, turning q0 by w h about a world axis
    # (its quaternions are single precision: 1e-7 over h = 10 ms is 1e-5 rad/s).
    from robot_iface.pybullet_arm import _angular_velocity

    rng = np.random.default_rng(11)
    h = 0.01
    for _ in range(20):
        q0 = pb.getQuaternionFromEuler(rng.uniform(-np.pi, np.pi, 3).tolist())
        w = rng.normal(size=3) * 2.0
        dq = pb.getQuaternionFromAxisAngle((w / np.linalg.norm(w)).tolist(),
                                           float(np.linalg.norm(w)) * h)
        _, q1 = pb.multiplyTransforms([0, 0, 0], dq, [0, 0, 0], q0)
        assert np.allclose(_angular_velocity(q0, q1, h), w, rtol=0.0, atol=1e-3)
    assert np.allclose(_angular_velocity(q0, q0, h), 0.0)


def test_culled_sensing_reads_what_casting_every_ray_reads():
    """sense casts only the rays that can hit an obstacle (numpy per board by default,
    proxgate.sim.cull per board and ray in the lock-step): the readings are those of all
    11 x 37 rays, for every shape, over random arm poses near the obstacles."""
    from proxgate.sim import cull
    from robot_iface import sensing
    from robot_iface.pybullet_arm import OBSTACLE_GROUP

    sc = scenario(
        {"name": "box", "material": "metal", "shape": "box", "size": [0.16, 0.15, 0.53],
         "pos": [0.6, 0.3, 0.3], "rpy": [0.2, 0.1, 0.45]},
        {"name": "bar", "material": "metal", "shape": "cylinder", "radius": 0.03,
         "length": 0.3, "pos": [0.3, 0.6, 0.5], "rpy": [1.2, 0.0, 0.3]},
        {"name": "ball", "material": "plastic", "shape": "sphere", "radius": 0.05,
         "pos": [-0.4, 0.5, 0.6]},
        {"name": "pipe", "material": "metal", "shape": "capsule", "radius": 0.04,
         "length": 0.2, "pos": [0.5, -0.4, 0.7], "rpy": [0.0, 1.3, 0.0]},
        {"name": "hand", "material": "human", "shape": "human_arm",
         "pos": [0.1, 0.7, 0.8], "rpy": [0.4, -0.6, 0.0]})
    rng = np.random.default_rng(3)
    with SimArm(CFG, sc) as arm:
        filters = [(None, None), (cull.boards, cull.rays)]
        seen = 0
        for _ in range(150):
            arm.reset(rng.uniform(arm.q_lower, arm.q_upper).clip(-np.pi, np.pi))
            pos, rot = arm._sensor_frames()
            starts, ends = sensing.ray_segments(pos, rot, arm._ray_dirs, arm.range_m)
            ids, fr = sensing.cast(pb, arm.client, starts, ends, OBSTACLE_GROUP)
            full = sensing.reduce_hits(ids, fr, arm.rays_per_sensor, arm.range_m,
                                       arm.material_of)
            seen += sum(d is not None for d, _ in full)
            for boards, rays in filters:
                arm.board_filter, arm.ray_filter = boards, rays
                assert arm.sense() == full
        assert seen > 20
