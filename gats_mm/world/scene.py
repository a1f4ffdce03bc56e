"""The MuJoCo tabletop (paper section 4.1, Language-Table): a square table, a fixed top-down
orthographic camera and up to ``MAX_BLOCKS`` free-floating blocks, rendered to RGB arrays.

Geometry. Table units (see ``description.py``) map to metres by ``METRES_PER_UNIT``: the table is
the square [-1, 1]^2 units, 0.6 m wide, its top surface at z = 0. The camera looks straight down
with an orthographic projection whose view is exactly the table, so pixel (row i, column j) of a
``size`` x ``size`` image covers x in [2j/size - 1, 2(j+1)/size - 1] and y in
[1 - 2(i+1)/size, 1 - 2i/size]: the image top is y = +1.

Blocks are prisms ``BLOCK_HEIGHT`` tall whose top face is one of ``SHAPES`` (``outline``), each
as large as fits in a circle of ``BLOCK_RADIUS`` around its area centroid, which is also the
block's centre of mass and its (x, y) in a ``Block``. One model serves every scene: each of the
``max_blocks`` bodies carries one geom per shape, and ``set_scene`` shows and enables the geom of
the block's shape (geom group 0, contacts on) and hides the others (group 5, contacts off), so a
scene change costs no recompilation. Unused bodies float (gravity compensated) off the table.

Lighting is ambient only: every surface shows its colour exactly (COLORS, TABLE_RGB) with no
shading or shadows, so a block's colour class reads reliably from its pixels.

The end effector (the agent's pusher, paper section 4.1): a white cylinder of ``EFFECTOR_RADIUS``
hovering just above the table on two slide joints (x, y), each driven by a position actuator, so
it pushes blocks through contacts and never touches the table. ``set_scene`` parks it off camera
(renders of a scene are what they were before the effector existed); ``place_effector`` puts it
on the table and ``move_effector`` sets the actuators' target. A second fixed camera, "side",
looks at the table obliquely in perspective, from in front of its bottom edge.
"""

from __future__ import annotations

import functools
import math
import numbers
import os

# Before importing mujoco: it picks its OpenGL backend at import, and EGL renders headless
# (no display on the project's machines). A user's own MUJOCO_GL still wins.
os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco
import numpy as np

from gats_mm.world.description import BLOCK_RADIUS, COLORS, MAX_BLOCKS, SHAPES, Block, Scene

METRES_PER_UNIT = 0.3  # 1 table unit = 0.3 m: a 0.6 m table, blocks 12 cm across
BLOCK_HEIGHT = 0.04  # m
BLOCK_MASS = 0.2  # kg, a wooden block of this size
BLOCK_FRICTION = (0.5, 0.005, 0.0001)  # sliding, torsional, rolling
TABLE_RGB = (0.5, 0.5, 0.5)  # neutral grey, far from every block colour
MAX_SIZE = 256  # largest image side the offscreen buffer is built for
MIN_SIZE = 16
STAR_INNER = 0.5  # star valley radius / tip radius: fat points survive 64 x 64 and blur
MOON_INNER = (0.8, 0.55)  # crescent bite: radius and centre offset, relative to the outer disc
EFFECTOR_RADIUS = 0.08  # table units: a disc 5 px across at 64 x 64
EFFECTOR_RGB = (1.0, 1.0, 1.0)  # white: far from the grey table and from every block colour
EFFECTOR_HEIGHT = 0.06  # m, its bottom EFFECTOR_LIFT above the table: it touches blocks only
EFFECTOR_LIFT = 0.002  # m
EFFECTOR_MASS = 1.0  # kg
EFFECTOR_KP = 2000.0  # N/m: with EFFECTOR_KV critically damped at 45 rad/s, it settles in ~0.1 s
EFFECTOR_KV = 90.0  # N s/m
EFFECTOR_FORCE = 10.0  # N, the actuators' limit: ~5x what pushing two blocks takes
EFFECTOR_PARKED = (-2.0, 0.0)  # m, off every camera's view
CAMERAS = ("top", "side")
SIDE_CAMERA = ((0.0, -0.6, 0.62), (0.0, -0.04, 0.0), 52)  # position (m), point looked at (m), fovy (degrees)
_VISIBLE, _HIDDEN = 0, 5  # geom groups: mujoco.Renderer draws groups 0-2 only by default
_CIRCLE_SIDES = 48


def _parked(body: int) -> tuple[float, float, float]:
    """Where unused body ``body`` floats (m): apart from the others, out of the camera's view."""
    return (2.0, 0.2 * body, 0.5)


def _regular(n: int, radius: float, phase: float) -> np.ndarray:
    angles = phase + 2 * math.pi * np.arange(n) / n
    return radius * np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _polygon_centroid(points: np.ndarray) -> np.ndarray:
    x, y = points[:, 0], points[:, 1]
    cross = x * np.roll(y, -1) - np.roll(x, -1) * y
    area = cross.sum() / 2
    return np.stack([((x + np.roll(x, -1)) * cross).sum(), ((y + np.roll(y, -1)) * cross).sum()]) / (6 * area)


def _crescent(samples: int = 24) -> np.ndarray:
    """A unit disc minus a smaller disc shifted to +x: horns point to +x. Counter-clockwise."""
    r, d = MOON_INNER
    tip_x = (1 + d * d - r * r) / (2 * d)  # where the two circles cross
    tip_y = math.sqrt(1 - tip_x * tip_x)
    outer_from = math.atan2(tip_y, tip_x)  # outer arc, counter-clockwise from the upper tip round the back
    outer = np.linspace(outer_from, 2 * math.pi - outer_from, samples)
    inner_from = math.atan2(-tip_y, tip_x - d)  # inner arc, clockwise back from the lower tip to the upper
    inner_to = math.atan2(tip_y, tip_x - d)
    inner = np.linspace(inner_from + 2 * math.pi, inner_to, samples)[1:-1]
    return np.concatenate(
        [
            np.stack([np.cos(outer), np.sin(outer)], axis=1),
            np.stack([d + r * np.cos(inner), r * np.sin(inner)], axis=1),
        ]
    )


@functools.cache
def outline(shape: str) -> np.ndarray:
    """A shape's top-face polygon at yaw 0, float [K, 2] in table units, counter-clockwise, its
    area centroid at the origin and its farthest vertex exactly ``BLOCK_RADIUS`` away. Tips of
    the star, pentagon and triangle point to +y; the moon's horns point to +x."""
    up = math.pi / 2
    polygons = {
        "cube": _regular(4, 1.0, math.pi / 4),
        "star": np.stack([_regular(5, 1.0, up), _regular(5, STAR_INNER, up + math.pi / 5)], axis=1).reshape(10, 2),
        "moon": _crescent(),
        "pentagon": _regular(5, 1.0, up),
        "triangle": _regular(3, 1.0, up),
        "circle": _regular(_CIRCLE_SIDES, 1.0, 0.0),
    }
    if shape not in polygons:
        raise ValueError(f"unknown shape {shape!r}; known: {', '.join(SHAPES)}")
    points = polygons[shape] - _polygon_centroid(polygons[shape])
    points *= BLOCK_RADIUS / np.linalg.norm(points, axis=1).max()
    points.setflags(write=False)
    return points


def _triangulate(polygon: np.ndarray) -> list[tuple[int, int, int]]:
    """Ear clipping of a simple counter-clockwise polygon [K, 2] (the star and moon are not
    convex, so a fan would not do); triangles are counter-clockwise index triples."""

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    left, triangles = list(range(len(polygon))), []
    while len(left) > 3:
        for k in range(len(left)):
            i, j, n = left[k - 1], left[k], left[(k + 1) % len(left)]
            a, b, c = polygon[i], polygon[j], polygon[n]
            if cross(a, b, c) <= 1e-12:
                continue  # reflex or flat corner: not an ear
            others = (polygon[m] for m in left if m not in (i, j, n))
            if any(cross(a, b, p) >= 0 and cross(b, c, p) >= 0 and cross(c, a, p) >= 0 for p in others):
                continue
            triangles.append((i, j, n))
            del left[k]
            break
        else:
            raise ValueError("polygon is not simple")
    triangles.append(tuple(left))
    return triangles


def _prism_xml(shape: str) -> str:
    """A closed, outward-facing prism mesh of a shape's outline, in metres, centred on z = 0.
    MuJoCo draws these faces; contacts use their convex hull (a star collides as a pentagon)."""
    top = outline(shape) * METRES_PER_UNIT
    k = len(top)
    half = BLOCK_HEIGHT / 2
    vertices = np.concatenate([np.c_[top, np.full(k, half)], np.c_[top, np.full(k, -half)]])
    faces = []
    for a, b, c in _triangulate(top):
        faces += [(a, b, c), (k + a, k + c, k + b)]  # top faces up, bottom faces down
    for i in range(k):
        j = (i + 1) % k
        faces += [(k + i, k + j, j), (k + i, j, i)]  # side quads, facing out of a ccw outline
    vertex = " ".join(f"{v:.6f}" for v in vertices.ravel())
    face = " ".join(str(i) for f in faces for i in f)
    return f'<mesh name="{shape}" vertex="{vertex}" face="{face}"/>'


def _model_xml(max_blocks: int) -> str:
    half_table = METRES_PER_UNIT
    radius = BLOCK_RADIUS * METRES_PER_UNIT
    # Inertia of the bounding cylinder: the exact one differs per shape and body inertia is fixed
    # at compile time; this keeps pushes and spins plausible for all of them.
    ixx = BLOCK_MASS * (3 * radius**2 + BLOCK_HEIGHT**2) / 12
    izz = BLOCK_MASS * radius**2 / 2
    friction = " ".join(map(str, BLOCK_FRICTION))
    bodies = []
    for b in range(max_blocks):
        geoms = "".join(
            # Compiled with contacts on (mujoco builds a mesh's convex hull only for colliding
            # geoms); set_scene turns them off for every geom but the shown one.
            f'<geom name="block{b}_{s}" type="mesh" mesh="{s}" group="{_HIDDEN}" friction="{friction}"/>'
            for s in SHAPES
        )
        bodies.append(
            f'<body name="block{b}" pos="{" ".join(map(str, _parked(b)))}" gravcomp="1"><freejoint/>'
            f'<inertial pos="0 0 0" mass="{BLOCK_MASS}" diaginertia="{ixx} {ixx} {izz}"/>{geoms}</body>'
        )
    table_rgba = " ".join(map(str, (*TABLE_RGB, 1)))
    effector_rgba = " ".join(map(str, (*EFFECTOR_RGB, 1)))
    effector_half = EFFECTOR_HEIGHT / 2
    gains = f'kp="{EFFECTOR_KP}" kv="{EFFECTOR_KV}" forcelimited="true" forcerange="-{EFFECTOR_FORCE} {EFFECTOR_FORCE}"'
    # The side camera: in front of the table's bottom edge (-y) and above it, looking at a point
    # just below the table's centre; xyaxes: image x is the world's +x, image y is up in the view.
    side_pos, side_target = np.array(SIDE_CAMERA[0]), np.array(SIDE_CAMERA[1])
    back = (side_pos - side_target) / np.linalg.norm(side_pos - side_target)
    side_y = " ".join(f"{v:.6f}" for v in np.cross(back, (1.0, 0.0, 0.0)))
    return f"""<mujoco model="gats-mm tabletop">
  <option timestep="0.002" integrator="implicitfast"/>
  <visual>
    <global offwidth="{MAX_SIZE}" offheight="{MAX_SIZE}"/>
    <headlight ambient="1 1 1" diffuse="0 0 0" specular="0 0 0"/>
  </visual>
  <asset>{"".join(_prism_xml(s) for s in SHAPES)}</asset>
  <worldbody>
    <geom name="table" type="plane" size="{half_table} {half_table} 0.01" rgba="{table_rgba}"
          friction="{friction}"/>
    <camera name="top" pos="0 0 1" projection="orthographic" fovy="{2 * half_table}"/>
    <camera name="side" pos="{" ".join(map(str, SIDE_CAMERA[0]))}" xyaxes="1 0 0 {side_y}" fovy="{SIDE_CAMERA[2]}"/>
    {"".join(bodies)}
    <body name="effector" pos="0 0 {EFFECTOR_LIFT + effector_half}">
      <joint name="effector_x" type="slide" axis="1 0 0"/>
      <joint name="effector_y" type="slide" axis="0 1 0"/>
      <geom name="effector" type="cylinder" size="{EFFECTOR_RADIUS * METRES_PER_UNIT} {effector_half}"
            mass="{EFFECTOR_MASS}" rgba="{effector_rgba}" friction="{friction}"/>
    </body>
  </worldbody>
  <actuator>
    <position name="effector_x" joint="effector_x" {gains}/>
    <position name="effector_y" joint="effector_y" {gains}/>
  </actuator>
</mujoco>"""


def _check_size(size: int) -> None:
    if not isinstance(size, numbers.Integral) or isinstance(size, bool) or not MIN_SIZE <= size <= MAX_SIZE:
        raise ValueError(f"image size must be an integer from {MIN_SIZE} to {MAX_SIZE} pixels, got {size!r}")


class World:
    """One tabletop model, its simulator state and an offscreen renderer.

    ``World(size=64, max_blocks=8)``: images are ``size`` x ``size`` (16..256). ``model`` and
    ``data`` are the ``mujoco.MjModel`` / ``mujoco.MjData`` for physics users: body ``block{i}``
    holds ``scene().blocks[i]``; body "effector" is the pusher, its joints' qpos its (x, y) in
    metres. Import this module before ``mujoco`` (or set ``MUJOCO_GL``) so
    that mujoco loads EGL. Once a process has rendered, workers it forks hang on EGL: start
    rendering workers with the "spawn" or "forkserver" multiprocessing method.
    """

    def __init__(self, size: int = 64, max_blocks: int = MAX_BLOCKS):
        _check_size(size)
        if not 1 <= max_blocks <= MAX_BLOCKS:
            raise ValueError(f"max_blocks must be from 1 to {MAX_BLOCKS}, got {max_blocks}")
        self.size, self.max_blocks = int(size), max_blocks
        self.model = mujoco.MjModel.from_xml_string(_model_xml(max_blocks))
        self.data = mujoco.MjData(self.model)
        self.renderer = mujoco.Renderer(self.model, height=self.size, width=self.size)
        self._cameras = {name: self.model.camera(name).id for name in CAMERAS}
        self._geoms = [[self.model.geom(f"block{b}_{s}").id for s in SHAPES] for b in range(max_blocks)]
        self._bodies = [self.model.body(f"block{b}").id for b in range(max_blocks)]
        self._qpos = [self.model.jnt_qposadr[self.model.body_jntadr[body]] for body in self._bodies]
        self._effector_qpos = [self.model.jnt_qposadr[self.model.joint(f"effector_{a}").id] for a in "xy"]
        self._effector_qvel = [self.model.jnt_dofadr[self.model.joint(f"effector_{a}").id] for a in "xy"]
        self._blocks: tuple[Block, ...] = ()
        self.set_scene(Scene())

    def set_scene(self, scene: Scene) -> None:
        """Show ``scene``: block i on body i at rest on the table at its (x, y, yaw), the effector
        parked off camera; the simulator restarts from rest (time 0, zero velocities)."""
        if len(scene.blocks) > self.max_blocks:
            raise ValueError(f"this World holds at most {self.max_blocks} blocks, the scene has {len(scene.blocks)}")
        model, data = self.model, self.data
        mujoco.mj_resetData(model, data)
        for b in range(self.max_blocks):
            block = scene.blocks[b] if b < len(scene.blocks) else None
            for s, geom in zip(SHAPES, self._geoms[b], strict=True):
                on = block is not None and block.shape == s
                model.geom_group[geom] = _VISIBLE if on else _HIDDEN
                model.geom_contype[geom] = model.geom_conaffinity[geom] = int(on)
                if on:
                    model.geom_rgba[geom] = (*COLORS[block.color], 1.0)
            body, qpos = self._bodies[b], self._qpos[b]
            model.body_contype[body] = model.body_conaffinity[body] = int(block is not None)  # broad phase
            model.body_gravcomp[body] = float(block is None)
            if block is None:
                data.qpos[qpos : qpos + 7] = (*_parked(b), 1, 0, 0, 0)
            else:
                xyz = (block.x * METRES_PER_UNIT, block.y * METRES_PER_UNIT, BLOCK_HEIGHT / 2)
                data.qpos[qpos : qpos + 7] = (*xyz, math.cos(block.yaw / 2), 0, 0, math.sin(block.yaw / 2))
        data.qpos[self._effector_qpos] = data.ctrl[:] = EFFECTOR_PARKED
        self._blocks = tuple(scene.blocks)
        mujoco.mj_forward(model, data)

    def place_effector(self, x: float, y: float) -> None:
        """Put the effector at rest at table point (x, y), its target there too."""
        self.data.qpos[self._effector_qpos] = self.data.ctrl[:] = (x * METRES_PER_UNIT, y * METRES_PER_UNIT)
        self.data.qvel[self._effector_qvel] = 0
        mujoco.mj_forward(self.model, self.data)

    def move_effector(self, x: float, y: float) -> None:
        """Set the effector's target to table point (x, y); ``step`` moves it there."""
        self.data.ctrl[:] = (x * METRES_PER_UNIT, y * METRES_PER_UNIT)

    def effector(self) -> tuple[float, float]:
        """Where the effector's centre is now, in table units."""
        x, y = self.data.qpos[self._effector_qpos] / METRES_PER_UNIT
        return float(x), float(y)

    def render(self, camera: str = "top") -> np.ndarray:
        """A camera's view of the current state: uint8 [size, size, 3]. "top" (the default) is
        the orthographic top-down view, row 0 at y = +1; "side" the oblique perspective one."""
        if camera not in self._cameras:
            raise ValueError(f"unknown camera {camera!r}; known: {', '.join(CAMERAS)}")
        self.renderer.update_scene(self.data, camera=self._cameras[camera])
        return self.renderer.render()

    def step(self, n: int = 1) -> None:
        """Advance the physics by ``n`` steps of ``model.opt.timestep`` (2 ms)."""
        mujoco.mj_step(self.model, self.data, nstep=n)

    def scene(self) -> Scene:
        """The blocks where the simulator has them now (after ``step``, say):
        positions in table units, yaw about the vertical axis in [0, 2 pi)."""
        blocks = []
        for b, block in enumerate(self._blocks):
            x, y, _, qw, _, _, qz = self.data.qpos[self._qpos[b] : self._qpos[b] + 7]
            yaw = (2 * math.atan2(qz, qw)) % (2 * math.pi)
            blocks.append(Block(block.color, block.shape, x / METRES_PER_UNIT, y / METRES_PER_UNIT, yaw))
        return Scene(tuple(blocks))

    def close(self) -> None:
        """Free the renderer's OpenGL context."""
        self.renderer.close()


@functools.cache
def _world(size: int) -> World:
    return World(size)


def render(scene: Scene, size: int = 64) -> np.ndarray:
    """Render ``scene``: uint8 [size, size, 3]. Reuses one World per size in this process."""
    _check_size(size)
    world = _world(size)
    world.set_scene(scene)
    return world.render()
