"""MuJoCo flex-cloth simulator: a square cloth on a table, folded by two mocap grippers.

This module owns the physics boundary. It builds the MJCF at run time from a `ClothConfig`,
exposes the cloth as a point cloud with its mesh, saves and restores the full state (grasps and
mocap poses included), and executes FFN's bimanual pick-and-place primitive.

It must not hold learning code, and it never returns positions from a diverged simulation: every
public call either returns finite, physical data or raises `SimulationDiverged` / `ValueError`.
"""

from __future__ import annotations

import dataclasses
import math

import mujoco
import numpy as np

from ffan_jax.errors import FfanError, InputError

__all__ = [
    "SIM_REVISION",
    "LEGACY_OVERRIDES",
    "STABILITY_OVERRIDES",
    "ActionResult",
    "ClothConfig",
    "ClothSim",
    "SimulationDiverged",
    "config_overrides",
    "simulator_record",
]

# Bumped by every change of this module that moves a fold with the same settings: recorded
# with the settings in each dataset's simulator.json (ffan_jax.data.generate), so a dataset made
# by an older simulator is refused rather than reused.
SIM_REVISION = 1

# Issue 15's stability fix (docs/simulator.md, "Stability settings"), the defaults since
# 2026-12-24: vertical air drag, a stiffer table contact, grasps that slip, and sub-steps with
# a short table contact time constant where cloth reaches the table fast (from a fall of
# 2.5 mm in a step, 1.5 mm earlier that day; grasps that let go above 0.06 N, 0.05 N earlier
# that day; the first three alone, with the table at (0.95, 0.99, 0.001), before).
# STABILITY_OVERRIDES names those five settings (at their defaults); LEGACY_OVERRIDES gives
# back the simulator before the switch, with which the figures dated before it were measured.
STABILITY_OVERRIDES = {
    "vertical_drag": 50.0,
    "table_solimp": (0.97, 0.995, 0.001),
    "grasp_max_force": 0.06,
    "substep_travel": 0.0025,
    "substep_solref": (0.004, 1.0),
}
LEGACY_OVERRIDES = {
    "vertical_drag": 0.0,
    "table_solimp": None,
    "grasp_max_force": math.inf,
    "substep_travel": math.inf,
    "substep_solref": None,
}


class SimulationDiverged(FfanError, RuntimeError):
    """Raised when the physics blows up (NaN, exploding velocity, cloth through the table)."""


@dataclasses.dataclass(frozen=True)
class ClothConfig:
    """Cloth, table, contact and primitive settings.

    Defaults follow FFN's SoftGym cloth (docs/simulator.md) where MuJoCo allows, and the speed
    settings measured in `ffan bench sim`.
    """

    grid: int = 25  # vertices per side; N = grid**2
    side: float = 0.29  # m between edge vertex centres (FFN: 0.2875)
    mass: float = 0.0054  # kg, whole cloth (FFN: 5.4 g)
    friction: float = 0.75  # FFN's dynamic friction
    self_collision: bool = True
    # Contact thickness. Flex contacts act between spheres/triangles inflated by this radius.
    radius: float = 0.002
    # Speed settings chosen with `ffan bench sim`: 8 ms steps, elliptic cones and a CG solve to
    # 1e-4 keep a self-colliding half fold under 2 s on one core at 25 x 25. None = by grid:
    # see `resolved_timestep`.
    timestep: float | None = None
    solver: str = "CG"
    cone: str = "elliptic"
    solver_iterations: int = 100
    solver_tolerance: float = 1e-4
    # Contact softness: table and cloth must share it or the cloth sinks (docs/simulator.md).
    solref: tuple[float, float] = (0.02, 1.0)
    solimp: tuple[float, float, float] = (0.9, 0.95, 0.001)
    # The table's impedance for cloth-table contacts, given priority over the cloth's; None =
    # the shared `solimp`. MuJoCo's soft contacts are scaled by the vertex mass, so a vertex
    # under a pile of n layers sinks about n times as deep as one carrying only itself:
    # (0.97, 0.995, 0.001) keeps piles above the table (docs/simulator.md, "Stability
    # settings").
    table_solimp: tuple[float, float, float] | None = (0.97, 0.995, 0.001)
    # Vertical air drag, 1/s: a damping of (vertex mass x this) on each vertex's z motion,
    # so that a falling flat cloth tends to g / vertical_drag. A near-horizontal sheet's drag
    # acts along its normal; a horizontal damping would make the carried cloth trail.
    vertical_drag: float = 50.0
    edge_damping: float = 0.002
    # Edge-length equalities: soft ones add up along the mesh, so on fine grids a held cloth
    # stretches and springs back after release. None = by grid: see `resolved_edge_solimp`.
    edge_solref: tuple[float, float] = (0.02, 1.0)
    edge_solimp: tuple[float, float, float] | None = None
    # A grasped vertex weighs ~10 mg yet drags half the cloth: near-hard impedance keeps it from
    # trailing the gripper by centimetres.
    grasp_solref: tuple[float, float] = (0.016, 1.0)
    grasp_solimp: tuple[float, float, float] = (0.99, 0.999, 0.001)
    # N: a grasp pulled harder than this lets go (the cloth slips out of the gripper), as a
    # pinch grasp does; inf = never. Folds from flat pull with at most 0.037 N (a 12 x 12 half
    # fold; the cloth weighs 0.053 N; experiments/tools/grasp_forces.py), a fold of a cloth
    # with its corners folded in 0.056 N (a multi-step goal); arms dragged apart beyond the
    # cloth's size stretch its edges several-fold, which whips it into the table once
    # released, unless the grasp lets go first. None = by grid: see
    # `resolved_grasp_max_force`.
    grasp_max_force: float | None = None
    # Sub-steps near the table. A contact is found at the start of a step and pushes back from
    # the next, so a vertex that reaches the table at v passes up to v x timestep below it
    # (0.5-0.8 m/s in the stability sweeps' deepest actions: 4-7 mm at 8 ms; docs/simulator.md,
    # "What the tail is made of"). A step in which a descending vertex would end within
    # `substep_band` of the table after falling more than `substep_travel` is taken as
    # ceil(fall / substep_travel) equal sub-steps, at most `max_substeps`, the grippers moved
    # along in between. inf = never. 2.5 mm, with `substep_solref`: docs/simulator.md, "A
    # contact time constant of two sub-steps" and "A cheaper trigger".
    substep_travel: float = 0.0025
    substep_band: float = 0.006
    max_substeps: int = 4
    # The table's contact solref during sub-steps; None = `solref`, as in whole steps. A
    # critically damped contact of time constant tau stops a vertex arriving at v about
    # v x tau / e past where the contact begins (0.82 m/s with 0.02 s: 6 mm), and MuJoCo keeps
    # tau at two steps or more, so only a sub-step can take a shorter one: (0.004, 1) is two
    # 2 ms sub-steps (longer sub-steps get their own two). It acts in sub-steps alone, so
    # without `substep_travel` it changes nothing; when set, the table takes priority for its
    # contacts.
    substep_solref: tuple[float, float] | None = (0.004, 1.0)
    # Primitive (FFN protocol).
    lift_height: float = 0.075  # m above the table while carrying
    place_height: float = 0.006  # m above the table where grippers release
    hold_time: float = 0.0  # s held at the place point before release
    release_height: float = 0.10  # m, grippers rise to this after release
    speed: float = 0.5  # m/s gripper speed
    grasp_radius: float = 0.016  # m, nearest vertex must be this close to a 3D pick point
    # Where a pick point is grasped: "vertex" (the gripper starts at the nearest vertex and
    # takes it to the place point) or "point" (the gripper starts at the pick point and carries
    # the nearest vertex at its offset, so the cloth at the pick point, not the vertex, goes to
    # the place point: SoftGym's picker, which moves its particle by place - pick, and a real
    # gripper on cloth between the mesh's vertices). Vertex-index and on-vertex picks (the mesh
    # policy's) are the same under both.
    grasp_at: str = "vertex"
    settle_speed: float = 0.05  # m/s: settling ends when max vertex speed falls below this
    settle_min_steps: int = 10
    settle_max_steps: int = 300
    workspace: float = 0.5  # |x|, |y| limit in m for picks and places
    # Divergence guards.
    max_speed: float = 20.0  # m/s, any vertex faster than this means the solver blew up
    min_z: float = -0.01  # m, a vertex below this went through the table
    # Camera (FFN: straight down from 0.65 m with 45 deg field of view).
    camera_height: float = 0.65
    camera_fovy: float = 45.0

    # Grids finer than this get 4 ms steps and near-hard edges (docs/simulator.md).
    FINE_GRID = 28

    def __post_init__(self):
        if self.grid < 3:
            raise InputError(f"grid must be >= 3, got {self.grid}")
        if self.grasp_at not in ("vertex", "point"):
            raise InputError(f"grasp_at must be 'vertex' or 'point', got {self.grasp_at!r}")
        if not (self.side > 0 and self.mass > 0):
            raise InputError("side and mass must be positive")
        if self.timestep is not None and not self.timestep > 0:
            raise InputError(f"timestep must be positive, got {self.timestep}")
        if self.grasp_max_force is not None and not self.grasp_max_force > 0:
            raise InputError(f"grasp_max_force must be > 0, got {self.grasp_max_force}")
        if not (math.isfinite(self.vertical_drag) and self.vertical_drag >= 0):
            raise InputError(f"vertical_drag must be finite and >= 0, got {self.vertical_drag}")
        if not self.substep_travel > 0:
            raise InputError(f"substep_travel must be > 0 (inf = off), got {self.substep_travel}")
        if not (math.isfinite(self.substep_band) and self.substep_band >= 0):
            raise InputError(f"substep_band must be finite and >= 0, got {self.substep_band}")
        if not (isinstance(self.max_substeps, int) and self.max_substeps >= 1):
            raise InputError(f"max_substeps must be an integer >= 1, got {self.max_substeps}")
        if self.substep_solref is not None:
            if len(self.substep_solref) != 2:
                raise InputError(
                    "substep_solref wants (time constant, damping ratio), "
                    f"got {self.substep_solref}"
                )
            tau, ratio = (float(v) for v in self.substep_solref)
            if not (tau > 0 and ratio > 0 and math.isfinite(tau) and math.isfinite(ratio)):
                raise InputError(
                    f"substep_solref wants a positive time constant and damping ratio, "
                    f"got {self.substep_solref}"
                )

    @property
    def resolved_timestep(self) -> float:
        """8 ms up to 28 x 28; 4 ms on finer grids, whose stiff edges need the smaller step."""
        if self.timestep is not None:
            return self.timestep
        return 0.008 if self.grid <= self.FINE_GRID else 0.004

    @property
    def resolved_edge_solimp(self) -> tuple[float, float, float]:
        """MuJoCo's default impedance up to 28 x 28; near-hard edges on finer grids, where soft
        edges let a 47 x 47 fold spring back by 5-13 cm."""
        if self.edge_solimp is not None:
            return self.edge_solimp
        return (0.9, 0.95, 0.001) if self.grid <= self.FINE_GRID else (0.95, 0.99, 0.001)

    @property
    def resolved_grasp_max_force(self) -> float:
        """0.06 N (a little over the cloth's weight, 0.053 N) from 12 x 12 up; never below,
        where a vertex is heavy enough for an ordinary fold to pull more (an 8 x 8 half fold:
        0.121 N). 0.07 and 0.1 N let a dragged cloth reach 3.9 mm into the table; 0.05 N lets
        go in a committed multi-step goal's fold (0.056 N): docs/simulator.md."""
        if self.grasp_max_force is not None:
            return self.grasp_max_force
        return STABILITY_OVERRIDES["grasp_max_force"] if self.grid >= 12 else math.inf

    @property
    def num_vertices(self) -> int:
        return self.grid * self.grid

    @property
    def spacing(self) -> float:
        return self.side / (self.grid - 1)


def config_overrides(items) -> dict:
    """`ClothConfig` overrides from "FIELD=V[,V...]" strings, as `ffan sim-sweep --set`,
    `ffan bench sim --set` and the replay tool take them: numeric fields only, a tuple field
    with as many values as it has, an int field with an integer. Raises ValueError naming the
    item for an unknown or non-numeric field, a missing value, a non-number or a wrong count."""
    fields = {f.name: f.type for f in dataclasses.fields(ClothConfig)}
    out = {}
    for item in items:
        key, _, val = item.partition("=")
        kind = str(fields.get(key, ""))
        if not val or not ("float" in kind or "int" in kind):
            numeric = sorted(k for k, t in fields.items() if "float" in str(t) or "int" in str(t))
            raise InputError(
                f"--set wants FIELD=VALUE with a numeric ClothConfig field, got {item!r}; "
                f"fields: {', '.join(numeric)}"
            )
        try:
            vals = [float(v) for v in val.split(",")]
        except ValueError:
            raise InputError(f"--set {key}: numbers only (comma-separated), got {val!r}") from None
        want = kind.count("float") if kind.startswith("tuple") else 1
        if len(vals) != want:
            raise InputError(f"--set {key}: wants {want} value(s), got {len(vals)} in {val!r}")
        if kind == "int":
            if not vals[0].is_integer():
                raise InputError(f"--set {key}: wants an integer, got {val!r}")
            vals = [int(vals[0])]
        out[key] = tuple(vals) if kind.startswith("tuple") else vals[0]
    ClothConfig(**out)  # the config's own checks (e.g. a timestep must be positive)
    return out


@dataclasses.dataclass
class ActionResult:
    """What one pick-and-place did."""

    grasped: np.ndarray  # (2,) int vertex index per arm, -1 where the arm was inactive
    steps: int  # physics steps taken
    settle_steps: int  # steps spent settling after release
    settled: bool  # True when the settle-speed threshold was reached before the step cap
    stable: bool  # always True on return: a diverged sim raises instead
    sim_time: float  # simulated seconds
    min_z: float  # m, the lowest vertex height seen at any physics step of the action
    # (2,) bool: the arm's grasp let go before the release (`ClothConfig.grasp_max_force`)
    slipped: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(2, dtype=bool))
    split_steps: int = 0  # steps taken as sub-steps near the table (`substep_travel`)


def _fmt(v) -> str:
    return " ".join(f"{x:g}" for x in np.atleast_1d(v))


def build_mjcf(cfg: ClothConfig) -> str:
    """The MJCF for a flat cloth centred at the origin, two mocap grippers and a top camera."""
    sp = cfg.spacing
    z0 = cfg.radius + 0.0005
    selfcollide = "auto" if cfg.self_collision else "none"
    contact = f'solref="{_fmt(cfg.solref)}" solimp="{_fmt(cfg.solimp)}" friction="{cfg.friction:g}"'
    table = contact
    if cfg.table_solimp is not None or cfg.substep_solref is not None:
        # The table's own parameters govern the cloth-table pairs (equal to the cloth's unless
        # table_solimp is set), so that a sub-step's solref reaches them alone.
        table_solimp = cfg.solimp if cfg.table_solimp is None else cfg.table_solimp
        table = (
            f'solref="{_fmt(cfg.solref)}" solimp="{_fmt(table_solimp)}" '
            f'friction="{cfg.friction:g}" priority="1"'
        )
    # The camera looks down -z by default; fovy is vertical.
    return f"""
<mujoco model="ffan_cloth">
  <option timestep="{cfg.resolved_timestep:g}" integrator="implicitfast"
          solver="{cfg.solver}" cone="{cfg.cone}" iterations="{cfg.solver_iterations}"
          tolerance="{cfg.solver_tolerance:g}"/>
  <size memory="256M"/>
  <visual><global offwidth="800" offheight="800"/><map znear="0.01" zfar="3"/></visual>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".8 .8 .8" rgb2=".7 .7 .7"
             width="64" height="64"/>
    <material name="table" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="0 0 1.5" dir="0 0 -1" directional="true"/>
    <geom name="table" type="plane" size="1 1 0.05" material="table" {table}/>
    <camera name="top" pos="0 0 {cfg.camera_height:g}" xyaxes="1 0 0 0 1 0"
            fovy="{cfg.camera_fovy:g}"/>
    <body name="gripper0" mocap="true" pos="0 0 {cfg.release_height:g}">
      <geom type="sphere" size="0.006" rgba="0.9 0.2 0.2 1" contype="0" conaffinity="0"
            group="4"/>
    </body>
    <body name="gripper1" mocap="true" pos="0 0 {cfg.release_height + 0.05:g}">
      <geom type="sphere" size="0.006" rgba="0.2 0.2 0.9 1" contype="0" conaffinity="0"
            group="4"/>
    </body>
    <flexcomp name="cloth" type="grid" count="{cfg.grid} {cfg.grid} 1"
              spacing="{sp:g} {sp:g} {sp:g}" pos="0 0 {z0:g}" radius="{cfg.radius:g}"
              dim="2" mass="{cfg.mass:g}" rgba="0.2 0.6 0.9 1">
      <edge equality="true" damping="{cfg.edge_damping:g}" solref="{_fmt(cfg.edge_solref)}"
            solimp="{_fmt(cfg.resolved_edge_solimp)}"/>
      <contact selfcollide="{selfcollide}" condim="3" {contact}/>
    </flexcomp>
  </worldbody>
  <equality>
    <connect name="grasp0" body1="gripper0" body2="cloth_0" anchor="0 0 0" active="false"
             solref="{_fmt(cfg.grasp_solref)}" solimp="{_fmt(cfg.grasp_solimp)}"/>
    <connect name="grasp1" body1="gripper1" body2="cloth_0" anchor="0 0 0" active="false"
             solref="{_fmt(cfg.grasp_solref)}" solimp="{_fmt(cfg.grasp_solimp)}"/>
  </equality>
</mujoco>
"""


class ClothSim:
    """One cloth simulation. Not thread-safe; use one instance per process or thread."""

    def __init__(self, cfg: ClothConfig | None = None):
        self.cfg = cfg or ClothConfig()
        self.model = mujoco.MjModel.from_xml_string(build_mjcf(self.cfg))
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._flex = 0
        self._vertadr = int(m.flex_vertadr[self._flex])
        self._nvert = int(m.flex_vertnum[self._flex])
        if self._nvert != self.cfg.num_vertices:
            raise RuntimeError(f"flex has {self._nvert} vertices, expected {self.cfg.num_vertices}")
        self._vert_body = m.flex_vertbodyid[self._vertadr : self._vertadr + self._nvert].copy()
        # Each vertex body has three slide joints (x, y, z): the z one's dof per vertex.
        self._zdof = m.jnt_dofadr[m.body_jntadr[self._vert_body]] + 2
        # A vertex's height: its body's rest height plus its z slide (the bodies hang off the
        # world, unrotated).
        self._zq = m.jnt_qposadr[m.body_jntadr[self._vert_body]] + 2
        self._z0 = m.body_pos[self._vert_body, 2].copy()
        if self.cfg.vertical_drag > 0:
            m.dof_damping[self._zdof] = m.body_mass[self._vert_body] * self.cfg.vertical_drag
        self._dt = float(m.opt.timestep)
        self.substeps_taken = 0  # steps split into sub-steps since construction
        self._grasp_eq = np.array(
            [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_EQUALITY, f"grasp{k}") for k in range(2)]
        )
        self._mocap = np.array(
            [
                m.body_mocapid[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, f"gripper{k}")]
                for k in range(2)
            ]
        )
        self._camera = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "top")
        # The renderer's far plane is `zfar` times the model's extent (about 0.87 m here): a top
        # camera within 2 cm of it would see the table clamped to it, nearer than the table, so
        # every pixel would read as cloth. Such a camera gets a far plane at twice its height;
        # lower cameras' depth (the default's included) is unchanged.
        if self.cfg.camera_height + 0.02 > m.vis.map.zfar * m.stat.extent:
            m.vis.map.zfar = 2.0 * self.cfg.camera_height / m.stat.extent
        self._table = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "table")
        # INTEGRATION covers eq_active and mocap poses (FULLPHYSICS does not); WARMSTART makes a
        # restored run repeat bit for bit, since the solver starts from the saved accelerations.
        self._state_spec = mujoco.mjtState.mjSTATE_INTEGRATION | mujoco.mjtState.mjSTATE_WARMSTART
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self._min_z = np.inf
        self._slipped = np.zeros(2, dtype=bool)
        # Depth images show the cloth alone: the gripper markers (geom group 4) are hidden.
        self._cloth_only = mujoco.MjvOption()
        self._cloth_only.geomgroup[4] = 0
        self._with_grippers = mujoco.MjvOption()
        self._with_grippers.geomgroup[4] = 1
        self.reset()
        self._flat = self.positions()

    # ------------------------------------------------------------------ mesh and state
    @property
    def num_vertices(self) -> int:
        return self._nvert

    @property
    def edges(self) -> np.ndarray:
        """(E, 2) int32 mesh edges as global vertex indices (vertex k = i * grid + j)."""
        m = self.model
        adr, num = m.flex_edgeadr[self._flex], m.flex_edgenum[self._flex]
        return (m.flex_edge[adr : adr + num] + 0).astype(np.int32)

    @property
    def triangles(self) -> np.ndarray:
        """(T, 3) int32 mesh triangles as global vertex indices."""
        m = self.model
        adr, num = m.flex_elemdataadr[self._flex], m.flex_elemnum[self._flex]
        dim = m.flex_dim[self._flex]
        return m.flex_elem[adr : adr + num * (dim + 1)].reshape(num, dim + 1).astype(np.int32)

    @property
    def flat_positions(self) -> np.ndarray:
        return self._flat.copy()

    def positions(self) -> np.ndarray:
        """(N, 3) float64 vertex positions, the cloth's point cloud."""
        return self.data.flexvert_xpos[self._vertadr : self._vertadr + self._nvert].copy()

    def reset(self, positions: np.ndarray | None = None) -> None:
        """Reset to the flat cloth, or to given (N, 3) vertex positions at rest."""
        m, d = self.model, self.data
        mujoco.mj_resetData(m, d)
        d.eq_active[self._grasp_eq] = 0
        for k in range(2):
            d.mocap_pos[self._mocap[k]] = (0.0, 0.0, self.cfg.release_height + 0.05 * k)
        if positions is not None:
            pos = self._check_points(positions, "positions", shape=(self._nvert, 3))
            # Vertex bodies carry three slide joints each; qpos is the offset from body pos.
            body_pos = m.body_pos[self._vert_body]  # (N, 3)
            qadr = m.jnt_qposadr[m.body_jntadr[self._vert_body]]  # (N,)
            for axis in range(3):
                d.qpos[qadr + axis] = pos[:, axis] - body_pos[:, axis]
        mujoco.mj_forward(m, d)

    def get_state(self) -> np.ndarray:
        """Full state: qpos, qvel, mocap poses, active grasps, grasped vertices, solver warmstart
        and time, as one float64 vector."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        state = np.empty(size)
        mujoco.mj_getState(self.model, self.data, state, self._state_spec)
        grasp_targets = self.model.eq_obj2id[self._grasp_eq].astype(np.float64)
        return np.concatenate([state, grasp_targets])

    def set_state(self, state: np.ndarray) -> None:
        """Restore a state from `get_state`, grasp targets included."""
        size = mujoco.mj_stateSize(self.model, self._state_spec)
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (size + 2,):
            raise InputError(f"state must have shape ({size + 2},), got {state.shape}")
        mujoco.mj_setState(self.model, self.data, state[:size], self._state_spec)
        self.model.eq_obj2id[self._grasp_eq] = state[size:].astype(np.int32)
        self.model.eq_data[self._grasp_eq, :6] = 0.0
        mujoco.mj_forward(self.model, self.data)

    # ------------------------------------------------------------------ validation
    def _check_points(self, x, name: str, shape: tuple[int, ...]) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != shape:
            raise InputError(f"{name} must have shape {shape}, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise InputError(f"{name} contains NaN or inf")
        return x

    def _check_workspace(self, pts: np.ndarray, name: str) -> None:
        w = self.cfg.workspace
        bad = np.abs(pts[:, :2]).max(axis=1) > w
        if np.any(bad):
            raise InputError(
                f"{name} {pts[bad][0].round(3).tolist()} is outside the workspace |x|,|y| <= {w} m"
            )
        if np.any(pts[:, 2] < -0.01) or np.any(pts[:, 2] > 0.5):
            raise InputError(f"{name} height must lie in [-0.01, 0.5] m")

    def nearest_vertex(self, point: np.ndarray) -> tuple[int, float]:
        """Index of the vertex nearest a 3D point, and its distance."""
        dist = np.linalg.norm(self.positions() - np.asarray(point)[None], axis=1)
        k = int(np.argmin(dist))
        return k, float(dist[k])

    # ------------------------------------------------------------------ physics
    def _check_stable(self, where: str) -> None:
        d, cfg = self.data, self.cfg
        x = self.positions()
        if not np.all(np.isfinite(x)) or not np.all(np.isfinite(d.qvel)):
            raise SimulationDiverged(f"NaN or inf in the state during {where} at t={d.time:.3f}s")
        if d.warning[mujoco.mjtWarning.mjWARN_BADQACC].number > 0:
            raise SimulationDiverged(
                f"MuJoCo reported a bad acceleration during {where} at t={d.time:.3f}s"
            )
        vmax = float(np.abs(d.qvel).max())
        if vmax > cfg.max_speed:
            raise SimulationDiverged(
                f"exploding velocity {vmax:.1f} m/s during {where} at t={d.time:.3f}s"
            )
        zmin = float(x[:, 2].min())
        if zmin < cfg.min_z:
            raise SimulationDiverged(
                f"cloth went through the table (z={zmin * 1000:.1f} mm) "
                f"during {where} at t={d.time:.3f}s"
            )
        for w in (mujoco.mjtWarning.mjWARN_CNSTRFULL, mujoco.mjtWarning.mjWARN_CONTACTFULL):
            if d.warning[w].number > 0:
                raise SimulationDiverged(
                    f"constraint memory overflow during {where} at "
                    f"t={d.time:.3f}s (too many contacts)"
                )

    def _substeps(self) -> int:
        """How many sub-steps the next step takes (`ClothConfig.substep_travel`)."""
        cfg = self.cfg
        if cfg.substep_travel == math.inf:
            return 1
        d, dt = self.data, self._dt
        vz = d.qvel[self._zdof]
        # The heights from qpos, not flexvert_xpos (one step old after mj_step, current after
        # set_state), so that a restored run splits the same steps as the live one.
        z = self._z0 + d.qpos[self._zq]
        near = (vz < 0) & (z + vz * dt < cfg.substep_band)
        if not near.any():
            return 1
        fall = float(-vz[near].min()) * dt
        return int(min(cfg.max_substeps, max(1, math.ceil(fall / cfg.substep_travel))))

    def _step(self, where: str, grippers: np.ndarray | None = None) -> None:
        """One physics step (several sub-steps near the table, see `_substeps`), with the
        grippers moved to `grippers` (2, 3) if given; tracks the lowest vertex."""
        d = self.data
        n = self._substeps()
        try:
            if n == 1:
                if grippers is not None:
                    d.mocap_pos[self._mocap] = grippers
                mujoco.mj_step(self.model, d)
            else:
                self.substeps_taken += 1
                start = d.mocap_pos[self._mocap].copy()
                self.model.opt.timestep = self._dt / n
                if self.cfg.substep_solref is not None:
                    self.model.geom_solref[self._table] = self.cfg.substep_solref
                try:
                    for k in range(1, n + 1):
                        if grippers is not None:
                            d.mocap_pos[self._mocap] = start + (grippers - start) * (k / n)
                        mujoco.mj_step(self.model, d)
                        self._track_min_z()
                finally:
                    self.model.opt.timestep = self._dt
                    self.model.geom_solref[self._table] = self.cfg.solref
        except mujoco.FatalError as e:  # arena overflow: contacts exploded
            raise SimulationDiverged(
                f"MuJoCo aborted during {where} at "
                f"t={self.data.time:.3f}s: {str(e).splitlines()[0]}"
            ) from e
        self._track_min_z()

    def _follow(self, path: np.ndarray, where: str, on_step=None) -> int:
        """Step the physics with the grippers along path (T, 2, 3). Returns steps taken."""
        for i, q in enumerate(path):
            self._step(where, q)
            if self.cfg.resolved_grasp_max_force < math.inf:
                self._check_grasp_force()
            if i % 10 == 9:
                self._check_stable(where)
            if on_step is not None:
                on_step(where, i, len(path))
        self._check_stable(where)
        return len(path)

    def _grasp_forces(self) -> np.ndarray:
        """(2,) N: the force each active grasp's constraint applies (0 where inactive)."""
        d = self.data
        ne = d.ne  # the equality rows come first in the constraint arrays
        eq_rows = d.efc_type[:ne] == int(mujoco.mjtConstraint.mjCNSTR_EQUALITY)
        ids, force = d.efc_id[:ne], d.efc_force[:ne]
        out = np.zeros(2)
        for k, eq in enumerate(self._grasp_eq):
            if d.eq_active[eq]:
                out[k] = np.linalg.norm(force[eq_rows & (ids == eq)])
        return out

    def _check_grasp_force(self) -> None:
        over = self._grasp_forces() > self.cfg.resolved_grasp_max_force
        if over.any():
            self.data.eq_active[self._grasp_eq[over]] = 0
            self._slipped |= over

    def _track_min_z(self) -> None:
        z = self.data.flexvert_xpos[self._vertadr : self._vertadr + self._nvert, 2]
        self._min_z = min(self._min_z, float(z.min()))

    def _segment(self, a: np.ndarray, b: np.ndarray) -> np.ndarray:
        """Synchronised straight-line gripper motion a->b (2, 3) at the configured speed."""
        length = float(np.linalg.norm(b - a, axis=1).max())
        k = max(1, math.ceil(length / (self.cfg.speed * self.cfg.resolved_timestep)))
        s = (np.arange(1, k + 1) / k)[:, None, None]
        return a[None] + (b - a)[None] * s

    def pick_and_place(self, pick, place, on_step=None) -> ActionResult:
        """Execute FFN's bimanual pick-and-place.

        pick, place: (2, 3) points in metres, or (2,) vertex indices; a row of NaN (points) or
        -1 (indices) marks an inactive arm. Points are snapped to the nearest vertex, which must
        lie within `grasp_radius` of the pick point; a vertex index places at that vertex's
        current position. Both arms move together and arrive together.

        on_step(phase, i, n), if given, is called after every physics step of the lift, carry,
        lower and hold phases (used for pictures of the fold in progress).
        Raises ValueError on bad input and SimulationDiverged if the physics blows up.
        """
        cfg = self.cfg
        pos = self.positions()
        pick_v, pick_p, place_p = self._parse_action(pick, place, pos)
        active = pick_v >= 0
        # The grasped vertex's offset from the gripper (0 unless grasp_at="point").
        offset = np.where(active[:, None], pos[np.clip(pick_v, 0, None)] - pick_p, 0.0)
        if not active.any():
            raise InputError("at least one arm must be active")
        self._min_z = float(pos[:, 2].min())
        self._slipped = np.zeros(2, dtype=bool)
        split_before = self.substeps_taken
        m, d = self.model, self.data
        for w in range(len(d.warning)):
            d.warning[w].number = 0
        # Park inactive grippers at their pick height so they do not drive the timing.
        start = np.where(active[:, None], pick_p, np.array([0.0, 0.0, cfg.release_height]))
        goal = np.where(active[:, None], place_p, start)
        for k in range(2):
            d.mocap_pos[self._mocap[k]] = start[k]
            if active[k]:
                eq = self._grasp_eq[k]
                m.eq_obj2id[eq] = self._vert_body[pick_v[k]]
                m.eq_data[eq, :6] = 0.0
                m.eq_data[eq, :3] = offset[k]  # the anchor on the gripper (no rotation)
                d.eq_active[eq] = 1
            else:
                d.eq_active[self._grasp_eq[k]] = 0
        mujoco.mj_forward(m, d)

        up = start.copy()
        up[active, 2] = cfg.lift_height
        over = goal.copy()
        over[active, 2] = cfg.lift_height
        low = goal.copy()
        low[active, 2] = cfg.place_height
        steps = self._follow(self._segment(start, up), "lift", on_step)
        steps += self._follow(self._segment(up, over), "carry", on_step)
        steps += self._follow(self._segment(over, low), "lower", on_step)
        hold = max(1, round(cfg.hold_time / cfg.resolved_timestep))
        steps += self._follow(np.repeat(low[None], hold, axis=0), "hold", on_step)
        d.eq_active[self._grasp_eq] = 0
        # The grippers hold no geoms, so their rise after release does not touch the cloth;
        # it is folded into the settle phase rather than simulated on its own.
        rise = low.copy()
        rise[:, 2] = cfg.release_height
        d.mocap_pos[self._mocap] = rise
        settle, settled = 0, False
        while settle < cfg.settle_max_steps:
            self._step("settle")
            settle += 1
            if settle % 5 == 0:
                self._check_stable("settle")
                if settle >= cfg.settle_min_steps and np.abs(d.qvel).max() < cfg.settle_speed:
                    settled = True
                    break
        self._check_stable("settle")
        # mj_step computes positions before it integrates, so after the last step flexvert_xpos
        # (and every derived quantity) is one step old, while set_state recomputes them. Without
        # this forward pass, the next action's pick and place points came from the stale
        # positions, and a run continued live drifted ~1 cm from one restored from get_state.
        mujoco.mj_forward(m, d)
        self._track_min_z()
        steps += settle
        grasped = np.where(active, pick_v, -1)
        return ActionResult(
            grasped=grasped,
            steps=steps,
            settle_steps=settle,
            settled=settled,
            stable=True,
            sim_time=steps * cfg.resolved_timestep,
            min_z=self._min_z,
            slipped=self._slipped.copy(),
            split_steps=self.substeps_taken - split_before,
        )

    def _parse_action(self, pick, place, pos):
        pick = np.asarray(pick)
        place = np.asarray(place)
        if pick.shape != place.shape:
            raise InputError(f"pick and place shapes differ: {pick.shape} vs {place.shape}")
        if pick.shape == (2,):  # vertex indices
            if not np.issubdtype(pick.dtype, np.integer) or not np.issubdtype(
                place.dtype, np.integer
            ):
                raise InputError("vertex-index picks and places must be integers")
            active = pick >= 0
            if np.any((pick >= self._nvert) | (place >= self._nvert)) or np.any(
                active & (place < 0)
            ):
                raise InputError(
                    f"vertex indices must lie in [0, {self._nvert}) (or -1 for an inactive arm)"
                )
            if active.all() and pick[0] == pick[1]:
                raise InputError("both arms would grasp the same vertex")
            pick_p = np.where(active[:, None], pos[np.clip(pick, 0, None)], np.nan)
            place_p = np.where(active[:, None], pos[np.clip(place, 0, None)], np.nan)
            return np.where(active, pick, -1), pick_p, place_p
        if pick.shape != (2, 3):
            raise InputError(f"pick and place must have shape (2, 3) or (2,), got {pick.shape}")
        pick = pick.astype(np.float64)
        place = place.astype(np.float64)
        active = ~np.isnan(pick).all(axis=1)
        for name, arr in (("pick", pick), ("place", place)):
            if not np.all(np.isfinite(arr[active])):
                raise InputError(f"{name} of an active arm contains NaN or inf")
            self._check_workspace(arr[active], name)
        pick_v = np.full(2, -1)
        for k in np.flatnonzero(active):
            v, dist = self.nearest_vertex(pick[k])
            if dist > self.cfg.grasp_radius:
                raise InputError(
                    f"pick {k} at {pick[k].round(3).tolist()} is {dist * 1000:.0f} mm "
                    f"from the cloth (grasp radius {self.cfg.grasp_radius * 1000:.0f} "
                    "mm)"
                )
            pick_v[k] = v
        if active.all() and pick_v[0] == pick_v[1]:
            raise InputError("both arms would grasp the same vertex")
        if self.cfg.grasp_at == "point":  # the gripper at the pick point, the vertex at its offset
            return pick_v, np.where(active[:, None], pick, np.nan), place
        # Grippers start at the grasped vertex, so it does not jump at the grasp.
        pick_p = np.where(active[:, None], pos[np.clip(pick_v, 0, None)], np.nan)
        return pick_v, pick_p, place

    # ------------------------------------------------------------------ rendering
    def _renderer(self, height: int, width: int) -> mujoco.Renderer:
        key = (height, width)
        if key not in self._renderers:
            self._renderers[key] = mujoco.Renderer(self.model, height=height, width=width)
        return self._renderers[key]

    def render_depth(self, size: int = 200, cloth_only: bool = True) -> np.ndarray:
        """(size, size) float32 top-down depth in metres; background (table) 0 if cloth_only.

        Row 0 is the +y edge of the image (image convention: rows grow downward = -y).
        """
        r = self._renderer(size, size)
        r.enable_depth_rendering()
        r.update_scene(self.data, camera=self._camera, scene_option=self._cloth_only)
        depth = r.render().astype(np.float32)
        r.disable_depth_rendering()
        if cloth_only:
            # The table plane lies at depth camera_height; anything nearer is cloth.
            depth = np.where(depth < self.cfg.camera_height - 1e-4, depth, 0.0).astype(np.float32)
        return depth

    def render_rgb(self, size: int = 400) -> np.ndarray:
        """(size, size, 3) uint8 top-down colour image."""
        r = self._renderer(size, size)
        r.update_scene(self.data, camera=self._camera, scene_option=self._with_grippers)
        return r.render().copy()

    def render_view(self, size: int = 400, azimuth: float = 90.0, elevation: float = -45.0):
        """(size, size, 3) uint8 oblique view, for pictures of folds in progress."""
        r = self._renderer(size, size)
        cam = mujoco.MjvCamera()
        cam.lookat[:] = (0.0, 0.0, 0.02)
        cam.distance = 0.6
        cam.azimuth = azimuth
        cam.elevation = elevation
        r.update_scene(self.data, camera=cam, scene_option=self._with_grippers)
        return r.render().copy()

    def camera(self, size: int = 200) -> Camera:
        """The top camera's pinhole model for images of the given size."""
        return Camera.top_down(self.cfg.camera_height, self.cfg.camera_fovy, size)

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()


@dataclasses.dataclass(frozen=True)
class Camera:
    """Pinhole camera. K: (3, 3) intrinsics; world_from_cam: (4, 4) extrinsics (OpenGL axes:
    x right, y up, looking down -z)."""

    K: np.ndarray
    world_from_cam: np.ndarray
    size: int

    @classmethod
    def top_down(cls, height: float, fovy_deg: float, size: int) -> Camera:
        f = 0.5 * size / math.tan(math.radians(fovy_deg) / 2)
        c = size / 2.0
        K = np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[2, 3] = height
        return cls(K=K, world_from_cam=T, size=size)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World points (N, 3) -> pixel coords (N, 2) as (u=col, v=row) floats, and depth (N,)."""
        pts = np.asarray(points, dtype=np.float64)
        cam_from_world = np.linalg.inv(self.world_from_cam)
        pc = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]  # (N, 3)
        depth = -pc[:, 2]
        # Image rows grow downward, camera y grows up.
        u = self.K[0, 0] * pc[:, 0] / depth + self.K[0, 2]
        v = -self.K[1, 1] * pc[:, 1] / depth + self.K[1, 2]
        return np.stack([u, v], axis=1), depth

    def deproject(self, uv: np.ndarray, depth: np.ndarray) -> np.ndarray:
        """Pixel coords (N, 2) (u=col, v=row; pixel centres at +0.5) and depth (N,) -> world
        points (N, 3)."""
        uv = np.asarray(uv, dtype=np.float64)
        depth = np.asarray(depth, dtype=np.float64)
        x = (uv[:, 0] - self.K[0, 2]) * depth / self.K[0, 0]
        y = -(uv[:, 1] - self.K[1, 2]) * depth / self.K[1, 1]
        pc = np.stack([x, y, -depth], axis=1)
        return pc @ self.world_from_cam[:3, :3].T + self.world_from_cam[:3, 3]

    def deproject_image(self, depth_image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Every nonzero-depth pixel -> world points (M, 3), and their (row, col) indices."""
        rows, cols = np.nonzero(depth_image > 0)
        uv = np.stack([cols + 0.5, rows + 0.5], axis=1)
        return self.deproject(uv, depth_image[rows, cols]), np.stack([rows, cols], axis=1)

    @property
    def pixel_size_at_table(self) -> float:
        """Metres per pixel on the table plane."""
        return float(self.world_from_cam[2, 3] / self.K[0, 0])


# setting -> its default, the behaviour before the setting existed (see `simulator_record`).
_RECORDED_UNLESS = {"grasp_at": "vertex"}


def simulator_record(cfg: ClothConfig) -> dict:
    """Every setting of this simulator (the ClothConfig's fields, defaults included, tuples as
    lists, the grasp limit as resolved for the grid), the MuJoCo version and SIM_REVISION, as
    JSON-ready values: what a dataset's simulator.json and a stability sweep's key record, so
    that the output of another simulator is refused rather than reused."""
    import json

    rec = json.loads(json.dumps(dataclasses.asdict(cfg)))
    # Settings added after the records began, at the default that is the behaviour from before
    # they existed, are left out: every earlier record (and cache key) stands for them.
    for name, before in _RECORDED_UNLESS.items():
        if rec.get(name) == before:
            del rec[name]
    # None = by grid: the limit in force, so that a change of that choice is a new record.
    rec["grasp_max_force"] = cfg.resolved_grasp_max_force
    rec["mujoco"] = mujoco.__version__
    rec["sim_revision"] = SIM_REVISION
    return rec
