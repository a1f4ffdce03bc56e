"""The scripted expert that demonstrates the agent's tasks (paper section 4.1: Language-Table's
demonstrations; ours are scripted, from simulator state).

Closed loop: every control step ``act`` looks at the current blocks and effector and plans
afresh, in three moves; the delta it chooses is discretised (``actions.to_bins``): the expert
acts in bins only.

1. **Where the block goes** (``_plan``). The goal names the block to push and its target point:
   the target cell's centre, one cell on in the named direction, the point on the named side of
   the reference block, touching the reference block, or (separating) a point farther from the
   other block than the threshold asks, straight away from it or turned by the least angle that
   stays on the table. A target point crowded by other blocks moves, within every family's
   tolerance, to where there is room (``_roomy``).
2. **The block's path.** The shortest path of the block's centre to its target that keeps
   ``BLOCK_CLEARANCE`` from every other block (``shortest_path``: a visibility graph over
   polygons round them); where there is none, tighter ones (other blocks may be brushed, never
   a reference block that must not be dragged), else the straight line. The push direction u
   heads ``LOOKAHEAD`` along it.
3. **The effector.** Pushing needs the effector behind the block, at the pre-push point
   P - ``STANDOFF`` u. When it is about there (within ``ALIGNED`` of straight behind the
   block's centre), it pushes along u, steering back onto the line through the block's centre.
   Otherwise it heads for a pre-push point along the shortest path that keeps ``CLEARANCE``
   from every block (round the pushed block when it is on the wrong side), or only ``CONTACT``
   from the others where that is the only way. Pre-push points come from u turned by up to 90
   degrees (``_pre_pushes``): the point must be on the table, clear of other blocks, and the push
   must not send the block off the table; the one chosen has the cheapest way there, its length
   plus ``TURN_COST`` per radian turned (plus ``TIGHT_COST`` for a tight way). A block in a
   corner is so pushed out along the edge first. Being a minimum over goals of the distance
   still to go, the choice holds from one step to the next.
"""

from __future__ import annotations

import math

import numpy as np

from gats_mm.agent.actions import MAX_DELTA, to_bins
from gats_mm.agent.env import EFFECTOR_REACH
from gats_mm.agent.tasks import REACH, SEPARATION, TOUCH, cell_centre, position, relative_target, side_point
from gats_mm.world.description import BLOCK_RADIUS, Scene
from gats_mm.world.language import Goal
from gats_mm.world.scene import EFFECTOR_RADIUS

CONTACT = BLOCK_RADIUS + EFFECTOR_RADIUS  # effector centre to block centre: never closer
CLEARANCE = CONTACT + 0.03  # how far the effector keeps from block centres when moving round
STANDOFF = CONTACT + 0.06  # pre-push point, behind the block
ALIGNED = math.radians(25)  # the effector pushes when this close (in angle) to straight behind
BLOCK_CLEARANCE = 2 * BLOCK_RADIUS + 0.07  # pushed block's centre to other blocks' centres
NUDGE = 2 * BLOCK_RADIUS - 0.15  # the tightest the block's path comes to others: corners may brush
TURN_COST = 2.5  # table units of effector travel worth one radian less turn of the push
TIGHT_COST = 0.5  # table units of travel worth keeping CLEARANCE rather than CONTACT
TIGHT = 0.05  # the tightest ways pass this much within CONTACT of other blocks
LOOKAHEAD = 0.15  # the push heads for the point this far along the block's path
SEPARATE_MARGIN = 0.15  # separate_blocks aims this much beyond its threshold
_ANGLES = np.linspace(0, 2 * np.pi, 12, endpoint=False)
_ROOM_OFFSETS = np.concatenate(
    [np.zeros((1, 2)), *(r * np.stack([np.cos(_ANGLES), np.sin(_ANGLES)], 1) for r in (0.06, 0.12))]
)
_CORNERS = 16  # corners of the polygon round each obstacle
_SLACK = 0.01  # how much closer than it is a start inside an obstacle's disc may pass it
_SEPARATE_TURNS = np.radians([0, *(sign * t for t in range(10, 100, 10) for sign in (1, -1))])
_TURNS = np.radians([0, *(sign * t for t in range(15, 95, 15) for sign in (1, -1))])  # turns of u tried


def shortest_path(
    start: np.ndarray, goal: np.ndarray, obstacles: np.ndarray, radius: float | np.ndarray, reach: float
) -> list[np.ndarray] | None:
    """The shortest path [points, the goal last] from ``start`` to ``goal`` (float [2] each)
    that keeps ``radius`` (float, or float [n]: one per obstacle) from every obstacle centre
    (float [n, 2]), through corners inside [-reach, reach]^2 of polygons round the obstacles.
    A start (goal) closer than its radius to an obstacle may leave (reach) it along segments
    that come no closer to it than the start (goal) is, less ``_SLACK``. None when there is no
    such path."""
    full = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(obstacles),))
    near_start = np.minimum(full, np.linalg.norm(obstacles - start, axis=1) - _SLACK)
    near_goal = np.minimum(full, np.linalg.norm(obstacles - goal, axis=1) - _SLACK)
    if _segments_free(start[None], goal[None], obstacles, np.minimum(near_start, near_goal))[0, 0]:
        return [goal]
    ring = full[:, None, None] / math.cos(math.pi / _CORNERS) + 1e-3
    angles = 2 * math.pi * np.arange(_CORNERS) / _CORNERS
    corners = (obstacles[:, None] + ring * np.stack([np.cos(angles), np.sin(angles)], 1)).reshape(-1, 2)
    keep = (np.abs(corners) <= reach).all(1)
    keep &= (np.linalg.norm(corners[:, None] - obstacles[None], axis=-1) >= full).all(1)
    nodes = np.concatenate([start[None], goal[None], corners[keep]])
    free = _segments_free(nodes, nodes, obstacles, full)
    free[0] = _segments_free(nodes[:1], nodes, obstacles, near_start)[0]
    free[:, 1] = free[1] = _segments_free(nodes[1:2], nodes, obstacles, near_goal)[0]
    free[0, 1] = free[1, 0] = False  # checked above
    weights = np.where(free, np.linalg.norm(nodes[:, None] - nodes[None], axis=-1), np.inf)
    # Dijkstra on the dense graph (tens of nodes).
    dist, previous, done = np.full(len(nodes), np.inf), np.full(len(nodes), -1), np.zeros(len(nodes), dtype=bool)
    dist[0] = 0.0
    while True:
        i = int(np.argmin(np.where(done, np.inf, dist)))
        if i == 1 or done[i] or not np.isfinite(dist[i]):
            break
        done[i] = True
        better = dist[i] + weights[i] < dist
        dist[better], previous[better] = dist[i] + weights[i][better], i
    if previous[1] < 0:
        return None
    path, i = [], 1
    while i != 0:
        path.append(nodes[i])
        i = previous[i]
    return path[::-1]


def _segments_free(a: np.ndarray, b: np.ndarray, obstacles: np.ndarray, radii: np.ndarray) -> np.ndarray:
    """bool [m, n]: whether the segment from a[i] to b[j] (float [m, 2], [n, 2]) keeps
    radii[k] from every obstacle centre k (float [k, 2])."""
    a, ab = a[:, None], b[None] - a[:, None]  # [m, 1, 2], [m, n, 2]
    ac = obstacles[:, None, None] - a[None]  # [k, m, 1, 2]
    t = np.clip((ac * ab).sum(-1) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)  # [k, m, n]
    gap = np.linalg.norm(ac - t[..., None] * ab, axis=-1)
    return (gap >= radii[:, None, None] - 1e-9).all(0)


def _route(start: np.ndarray, goal: np.ndarray, obstacles: np.ndarray, tiers: list[np.ndarray], reach: float):
    """The shortest path for the first of ``tiers`` (radii float [n], one per obstacle) that has
    one; the straight line (pushing through) when none has."""
    for radii in tiers:
        path = shortest_path(start, goal, obstacles, radii, reach)
        if path is not None:
            return path
    return [goal]


def along_path(start: np.ndarray, path: list[np.ndarray], distance: float) -> np.ndarray:
    """The point ``distance`` along the polyline from ``start`` through ``path`` (its end if
    the polyline is shorter)."""
    here = start
    for point in path:
        length = np.linalg.norm(point - here)
        if length >= distance:
            return here + (point - here) * (distance / length)
        distance -= length
        here = point
    return here


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-9 else np.array([1.0, 0.0])


def _plan(goal: Goal, start_scene: Scene, scene: Scene) -> tuple[int, np.ndarray, np.ndarray]:
    """Which block to push (index into scene.blocks), its target point, and float [n] the least
    distance its centre's path may come to each block's (0: none kept, for the block itself and
    the block it is to touch; 2 * BLOCK_RADIUS + 0.02 for a reference block it must not drag):
    step 1 of the module docstring."""
    names = [(b.color, b.shape) for b in scene.blocks]
    a = names.index(goal.blocks[0])
    pa = position(scene, goal.blocks[0])
    centres = np.array([(b.x, b.y) for b in scene.blocks])
    spacing = np.full(len(centres), NUDGE)
    spacing[a] = 0.0
    if goal.family == "block2absolutelocation":
        return a, _roomy(cell_centre(goal.target), np.delete(centres, a, axis=0)), spacing
    if goal.family == "block2relativelocation":
        target = relative_target(goal.target, position(start_scene, goal.blocks[0]))
        return a, _roomy(target, np.delete(centres, a, axis=0)), spacing
    b = names.index(goal.blocks[1])
    pb = position(scene, goal.blocks[1])
    if goal.family == "block2block":
        spacing[b] = 0.0
        return a, pb + _unit(pa - pb) * (TOUCH - 0.1), spacing
    if goal.family == "block2block_relative_location":
        spacing[b] = 2 * BLOCK_RADIUS + 0.02
        return a, _roomy(side_point(goal.target, pb), np.delete(centres, a, axis=0)), spacing
    # separate_blocks: push the first-named block (the one the instruction moves) straight away
    # from the other, or turned by the least angle that keeps its target on the table; the
    # other block only when the first has no way out. Geometry alone decides (no effector), so
    # the choice holds from step to step.
    start = np.linalg.norm(position(start_scene, goal.blocks[0]) - position(start_scene, goal.blocks[1]))
    wanted = start + SEPARATION + SEPARATE_MARGIN
    for pushed, p, q in ((a, pa, pb), (b, pb, pa)):
        away = math.atan2(*(p - q)[::-1])
        for turn in _SEPARATE_TURNS:
            v = np.array([math.cos(away + turn), math.sin(away + turn)])
            w = p - q  # solve |w + L v| = wanted for L >= 0
            length = -(w @ v) + math.sqrt(max((w @ v) ** 2 - (w @ w - wanted**2), 0.0))
            target = p + length * v
            if (np.abs(target) <= REACH - 0.05).all():
                spacing = np.full(len(centres), NUDGE)
                spacing[pushed] = 0.0
                return pushed, target, spacing
    return a, pa + (pa - pb), spacing


def goal_point(goal: Goal, start_scene: Scene, scene: Scene) -> tuple[float, float]:
    """Where the expert takes the block it pushes, in this state (step 1 of the module docstring):
    the target point of the block the instruction names, or of the other one for a
    ``separate_blocks`` whose named block has no way out. What the demonstrations record as
    ``goal`` for the finder (:mod:`gats_mm.agent.find`)."""
    x, y = _plan(goal, start_scene, scene)[1]
    return float(x), float(y)


def _roomy(target: np.ndarray, others: np.ndarray) -> np.ndarray:
    """The point within 0.12 of ``target`` (inside the tolerance of every target family)
    with the most room round it, up to BLOCK_CLEARANCE from the other blocks' centres, less
    half its distance from the target: the target itself when nothing is in its way."""
    if not len(others):
        return target
    points = np.clip(target + _ROOM_OFFSETS, -REACH, REACH)
    room = np.minimum(np.linalg.norm(points[:, None] - others[None], axis=-1).min(1), BLOCK_CLEARANCE)
    return points[int(np.argmax(room - 0.5 * np.linalg.norm(points - target, axis=1)))]


def act(goal: Goal, start_scene: Scene, scene: Scene, effector: tuple[float, float]) -> np.ndarray:
    """The expert's action for this state: bins int64 [2] (``actions.from_bins`` gives the delta)."""
    e = np.asarray(effector, dtype=np.float64)
    pushed, target, spacing = _plan(goal, start_scene, scene)
    centres = np.array([(b.x, b.y) for b in scene.blocks])
    p = centres[pushed]
    others = np.delete(centres, pushed, axis=0)
    kept = spacing > 0
    tiers = [np.maximum(r, spacing[kept]) for r in (BLOCK_CLEARANCE, 2 * BLOCK_RADIUS - TIGHT, NUDGE)]
    route = _route(p, target, centres[kept], tiers, REACH)
    u = _unit(along_path(p, route, LOOKAHEAD) - p)
    # The pre-push point with the cheapest way there (step 3 of the module docstring).
    candidates = _pre_pushes(u, p, others) or [(u, np.clip(p - STANDOFF * u, -EFFECTOR_REACH, EFFECTOR_REACH), 0.0)]
    best, delta = math.inf, None
    # Cheapest-looking first (straight-line distance + turn); stop once that bound is worse. A
    # way within CLEARANCE (CONTACT - TIGHT) of other blocks costs TIGHT_COST (twice that) more.
    for v, behind, turn in sorted(candidates, key=lambda c: np.linalg.norm(c[1] - e) + TURN_COST * c[2]):
        if np.linalg.norm(behind - e) + TURN_COST * turn >= best:
            break
        if (p - e) @ v > math.cos(ALIGNED) * np.linalg.norm(e - p) and np.linalg.norm(e - p) < STANDOFF + 0.08:
            side = np.array([-v[1], v[0]])
            best = TURN_COST * turn
            delta = v * min(MAX_DELTA, np.linalg.norm(target - p) + 0.02) - side * ((e - p) @ side)
            continue
        for clearance, extra in ((CLEARANCE, 0.0), (CONTACT, TIGHT_COST), (CONTACT - TIGHT, 2 * TIGHT_COST)):
            radii = np.full(len(centres), clearance)
            radii[pushed] = max(clearance, CONTACT)  # never into the block to push
            path = shortest_path(e, behind, centres, radii, EFFECTOR_REACH)
            if path is not None:
                cost = sum(np.linalg.norm(b - a) for a, b in zip([e, *path[:-1]], path, strict=True))
                if cost + TURN_COST * turn + extra < best:
                    best, delta = cost + TURN_COST * turn + extra, along_path(e, path, MAX_DELTA) - e
                break
    if delta is None:  # no way at all: straight to the least turned pre-push point
        delta = candidates[0][1] - e
    delta = delta * min(1.0, MAX_DELTA / max(np.abs(delta).max(), 1e-9))  # keep its direction
    return to_bins(delta)


def _pre_pushes(u: np.ndarray, p: np.ndarray, others: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, float]]:
    """(direction v, pre-push point, |turn|) for pushing a block at ``p`` along ``u`` turned by
    each of ``_TURNS``: v and P - STANDOFF v brought into the effector's range, left out where
    that point is no longer behind the block (within ALIGNED / 2) or lies in another block, or
    where v would push the block off the table ([-REACH, REACH]^2, or farther out than it is)."""
    c, s = np.cos(_TURNS), np.sin(_TURNS)
    v = np.stack([c * u[0] - s * u[1], s * u[0] + c * u[1]], 1)  # [n, 2]
    behind = np.clip(p - STANDOFF * v, -EFFECTOR_REACH, EFFECTOR_REACH)
    gap = np.linalg.norm(p - behind, axis=1)
    ok = (gap >= CONTACT - 0.02) & (((p - behind) * v).sum(1) >= gap * math.cos(ALIGNED / 2))
    ok &= ~(np.abs(p + LOOKAHEAD * v) > np.maximum(np.abs(p), REACH)).any(1)
    if len(others):
        ok &= (np.linalg.norm(behind[:, None] - others[None], axis=-1) >= CONTACT).all(1)
    return [(v[i], behind[i], abs(float(_TURNS[i]))) for i in np.flatnonzero(ok)]
