"""MuJoCo scenes: a table plane, a flex cloth, a top-down depth camera and a gripper (arm or picker).

Composed with dm_control's `mjcf`: what does not depend on the cloth once per process, the whole scene compiled
once per episode. Cloth settings are the ones measured to
work on MuJoCo 4 (docs/reference.md §6): discrete integrator, CG solver, 6.25 ms steps, a light cloth with
self-collision, a plane (not a box) for the table.
"""
from __future__ import annotations

import copy
import functools
from dataclasses import dataclass, field

import numpy as np

from tasks.camera import CameraInfo
from tasks.names import MODES  # re-exported: the names live in tasks/names.py
from tasks.render import Renderer

ROBOT_GEOM_GROUP = 3        # hidden in observations: the policy sees cloth and table only
WORKSPACE_HALF_M = 0.36     # actions must stay within |x|, |y| <= this (the camera's view of the table)
MAX_ACTION_HEIGHT_M = 0.30
GRASP_SLOTS = 16            # the most cloth vertices one grasp can pinch (tasks.primitive)


@dataclass(frozen=True)
class ClothMaterial:
    """Shell material of the cloth; areal density makes garments as light per square metre as the towel."""
    areal_density_kg_m2: float = 0.06 / 0.30**2
    radius_m: float = 0.003
    young_pa: float = 2e5      # 4x the 5e4 of docs/reference.md §6: 4-16 % carry strain instead of 8-44 %, and half the simulation time
    poisson: float = 0.2
    thickness_m: float = 1e-3
    damping: float = 1e-3
    friction: float = 0.8
    self_collision: bool = True  # off only to show what goes wrong: folded layers pass through
    elastic2d: str = "both"     # "both": stretch and bending; "stretch": a limp cloth that keeps its creases


@dataclass(frozen=True)
class SceneConfig:
    image_size: int = 224
    camera_height_m: float = 0.80
    camera_fovy_deg: float = 48.0
    # 6.25 ms: a fifth less time than 5 ms, towel folds within 0.2-0.7 mm of 5 ms's, every physics and
    # validity test green. 7.5 ms let 6 % of a trouser leg end under the other leg and a trouser fold stand
    # 7 cm high; 10 ms breaks the half fold (docs/reference.md §6).
    timestep_s: float = 0.00625
    solver_iterations: int = 30      # 50 cost 15 % more in stacks (CG stops at the limit there), same folds
    solver_tolerance: float = 1e-5   # MuJoCo's 1e-8 costs 20 % more time with the same folds
    island_discovery: bool = False   # the cloth is one island: finding it each step buys nothing
    table_friction: float = 1.0      # cloth on table (the table's contact priority makes it so); cloth on cloth: the material's
    material: ClothMaterial = field(default_factory=ClothMaterial)

    def camera(self) -> CameraInfo:
        return CameraInfo(self.image_size, self.image_size, self.camera_fovy_deg, (0.0, 0.0, self.camera_height_m))


def triangle_areas(vertices: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    a, b, c = (vertices[triangles[:, k]] for k in range(3))
    return 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)


@dataclass
class Hand:
    """One gripper: the body the grasp constraints pull on, their equality ids, and its arm (None for a picker)."""
    body_name: str
    body_id: int
    eq_ids: np.ndarray
    arm: object | None
    mocap_id: int = -1


@dataclass
class _Frame:
    """Everything of a scene but the cloth: the MJCF root (table, cameras, light, hands), prototypes of
    its arms (with their IK models) and the names of the bodies the grasps pull on."""
    root: object
    arms: list
    gripper_names: list[str]
    cloth_index: int      # the cloth's place among the worldbody's children (body order is dof order)


@functools.lru_cache(maxsize=4)
def _frame(mode: str, config: SceneConfig) -> _Frame:
    """The instance-independent part of a scene, built once per process: parsing dm_control's Kinova
    MJCF took 0.15-0.3 s of every reset in arm mode, ten times as long as compiling the scene."""
    from dm_control import mjcf

    camera_info = config.camera()
    root = mjcf.RootElement(model="langfold")
    root.compiler.angle = "radian"
    root.option.set_attributes(timestep=config.timestep_s, integrator="discrete", solver="CG",
                               iterations=config.solver_iterations, tolerance=config.solver_tolerance)
    if not config.island_discovery:
        root.option.flag.island = "disable"
    size = max(640, config.image_size)
    getattr(root.visual, "global").set_attributes(offwidth=size, offheight=size)
    root.visual.quality.shadowsize = 0
    root.asset.add("texture", name="grid", type="2d", builtin="checker", width=64, height=64,
                   rgb1=[0.55, 0.5, 0.45], rgb2=[0.5, 0.45, 0.4])
    root.asset.add("material", name="table", texture="grid", texrepeat=[8, 8])
    root.worldbody.add("light", pos=[0.3, -0.3, 1.5], dir=[-0.2, 0.2, -1], castshadow=False)
    root.worldbody.add("geom", name="table", type="plane", size=[0.6, 0.6, 0.01], material="table",
                       friction=[config.table_friction, 0.005, 0.0001], priority=1)
    root.worldbody.add("camera", name="top", pos=list(camera_info.position),
                       xyaxes=[1, 0, 0, 0, 1, 0], fovy=config.camera_fovy_deg)
    # Diagonally opposite the arm, so the robot does not hide the cloth in pictures for people.
    root.worldbody.add("camera", name="side", pos=[0.55, 0.75, 0.8],
                       xyaxes=[-0.806, 0.591, 0.0, -0.386, -0.526, 0.758], fovy=50)
    cloth_index = len(root.worldbody.all_children())

    # Two hands, as the paper's two pickers: a sub-task the paper folds with both (a towel's edge, a
    # garment's hem or leg) is one two-handed move; every other move uses hand 0 alone.
    arms, gripper_names = [], []
    for hand, (y, yaw) in enumerate(((-0.45, np.pi / 2), (0.45, -np.pi / 2))):
        if mode == "picker":
            name = "picker" if hand == 0 else f"picker_{hand}"
            picker = root.worldbody.add("body", name=name, mocap=True, pos=[0.1 * hand, 0, 0.4])
            picker.add("geom", type="sphere", size=[0.012], contype=0, conaffinity=0,
                       group=ROBOT_GEOM_GROUP, rgba=[0.9, 0.3, 0.2, 1])
            gripper_names.append(name)
        else:
            from tasks.arm import KinovaArm
            # Hand 0 beside the table's near edge, hand 1 facing it from the far edge.
            arm = KinovaArm(base_pos=(0.0, y, 0.0), base_yaw=yaw, name="jaco_arm" if hand == 0 else f"jaco_arm_{hand}")
            arm.attach(root)
            arms.append(arm)
            gripper_names.append(arm.GRIP_BODY)
    if mode == "arm":
        for geom in root.find_all("geom"):
            if geom.name != "table" and geom.parent is not root.worldbody:
                geom.group = ROBOT_GEOM_GROUP
    return _Frame(root, arms, gripper_names, cloth_index)


class Scene:
    """A compiled scene with handles to what the primitive and the observations need."""

    def __init__(self, vertices: np.ndarray, triangles: np.ndarray, mode: str, config: SceneConfig = SceneConfig(),
                 bending_scale: float = 1.0, young_scale: float = 1.0):
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; accepted: {', '.join(MODES)}")
        import mujoco

        self.mode = mode
        self.config = config
        self.camera_info = config.camera()
        frame = _frame(mode, config)
        root = frame.root

        material = config.material
        mass = material.areal_density_kg_m2 * float(triangle_areas(vertices, triangles).sum())
        points = np.asarray(vertices, dtype=np.float64).copy()
        points[:, 2] += material.radius_m  # rest on the table, not in it
        cloth = root.worldbody.insert("flexcomp", frame.cloth_index, name="cloth", type="direct", dim=2,
                                      point=points.ravel().tolist(), element=np.asarray(triangles).ravel().tolist(),
                                      radius=material.radius_m, mass=mass, rgba=[0.2, 0.45, 0.8, 1.0])
        # MuJoCo's shell stretches with E t and bends with E t^3: scale t by sqrt(s) and E by 1 / sqrt(s) to
        # scale bending by s (the mesh's ClothMesh.bending_scale) at the same in-plane stiffness; the mesh's
        # young_scale then scales both.
        thickness = material.thickness_m * np.sqrt(bending_scale)
        young = material.young_pa * young_scale / np.sqrt(bending_scale)
        cloth.elasticity.set_attributes(young=young, poisson=material.poisson, thickness=thickness,
                                        elastic2d=material.elastic2d, damping=material.damping)
        cloth.contact.set_attributes(condim=3, friction=[material.friction],
                                     selfcollide="auto" if material.self_collision else "none")
        # The fingers: one stiff connect per pinched vertex (time constant = 2 steps: the default one lets
        # a grasped vertex lag ~1 cm). Slot 0 of a hand holds the vertex nearest its pick point.
        grasps = [root.equality.add("connect", name=f"grasp_{hand}_{slot}", body1=gripper_name, body2="cloth_0",
                                    anchor=[0, 0, 0], active=False, solref=[2 * config.timestep_s, 1.0])
                  for hand, gripper_name in enumerate(frame.gripper_names) for slot in range(GRASP_SLOTS)]
        try:
            xml, assets = root.to_xml_string(), root.get_assets()
        finally:   # the frame serves every scene of this process: take this scene's cloth out again
            for element in (cloth, *grasps):
                element.remove()
        self.model = mujoco.MjModel.from_xml_string(xml, assets=assets)
        self.data = mujoco.MjData(self.model)
        # Each scene's arms carry their own IK warm start: copies of the frame's prototypes.
        self.arms = [copy.deepcopy(arm) for arm in frame.arms]
        gripper_names = frame.gripper_names
        m = self.model
        self.flex_id = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_FLEX, "cloth")
        start, count = m.flex_vertadr[self.flex_id], m.flex_vertnum[self.flex_id]
        self.vertex_body_ids = m.flex_vertbodyid[start:start + count].copy()
        edge_start, edge_count = m.flex_edgeadr[self.flex_id], m.flex_edgenum[self.flex_id]
        self._edge_slice = slice(edge_start, edge_start + edge_count)
        self.hands = [Hand(body, mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body),
                           np.array([mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp_{hand}_{slot}")
                                     for slot in range(GRASP_SLOTS)]),
                           self.arms[hand] if self.arms else None)
                      for hand, body in enumerate(gripper_names)]
        for hand in self.hands:
            hand.mocap_id = int(m.body_mocapid[hand.body_id])
        self.grasp_eq_ids = np.concatenate([hand.eq_ids for hand in self.hands])
        self.grasp_eq_id = int(self.hands[0].eq_ids[0])     # hand 0's first slot: the vertex it picked
        self.table_depth = config.camera_height_m
        self._renderers: dict[tuple[int, int], Renderer] = {}
        for arm in self.arms:
            arm.bind(m, self.data)
            arm.home(self.data)
        mujoco.mj_forward(m, self.data)

    # -- state ---------------------------------------------------------------------------------------
    def cloth_positions(self) -> np.ndarray:
        """Ground-truth vertex positions (N, 3), metres; for the oracle and the metrics only."""
        return self.data.xpos[self.vertex_body_ids].copy()

    def max_edge_strain(self) -> float:
        """Largest relative stretch |l / l0 - 1| over the cloth's edges, from the edge lengths MuJoCo keeps
        (as current as `cloth_positions`); the same as tasks.metrics.edge_strain on them, at a tenth of the
        cost, which matters because the primitive asks after every physics step."""
        edges = self._edge_slice
        return float(np.abs(self.data.flexedge_length[edges] / self.model.flexedge_length0[edges] - 1.0).max())

    # -- rendering -----------------------------------------------------------------------------------
    def _renderer_for(self, width: int, height: int) -> Renderer:
        # One renderer per image size: depth observations and RGB pictures alternate while recording.
        if (width, height) not in self._renderers:
            self._renderers[(width, height)] = Renderer(self.model, width, height)
        return self._renderers[(width, height)]

    def render_depth(self) -> np.ndarray:
        """Top-down depth image (H, W) float32, metres along the optical axis; the robot is not drawn."""
        import mujoco
        size = self.config.image_size
        option = mujoco.MjvOption()
        option.geomgroup[ROBOT_GEOM_GROUP] = 0
        return self._renderer_for(size, size).depth(self.data, "top", option)

    def render_rgb(self, camera: str = "side", size: int = 320) -> np.ndarray:
        """An RGB picture for people (robot drawn), uint8 (H, W, 3)."""
        import mujoco
        option = mujoco.MjvOption()
        option.geomgroup[ROBOT_GEOM_GROUP] = 1   # MuJoCo hides groups 3-5 by default
        return self._renderer_for(size, size).rgb(self.data, camera, option)

    def close(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
