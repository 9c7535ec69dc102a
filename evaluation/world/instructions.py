"""R2R-style instructions from a shortest path: rooms left and entered, turns at landmarks, and
the landmark to stop at ("Walk out of the brick room and turn left at the red box. Go down the
hallway, enter the marble room and stop next to the blue ball.")."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from evaluation.world.navgrid import NavGrid
from evaluation.world.scenes import ObjectSpec, Scene

#: Corners sharper than this (degrees) are described as turns.
TURN_MIN_DEG: float = 35.0
#: A landmark within this distance (metres, from its bounding circle) of a corner names it.
LANDMARK_NEAR_M: float = 1.5


def yaw_of(vector: np.ndarray) -> float:
    """Heading (0 faces -z, left positive) of an (x, z) direction."""
    return math.atan2(-float(vector[0]), -float(vector[1]))


def wrap(angle: float) -> float:
    return (angle + math.pi) % (2 * math.pi) - math.pi


@dataclass(frozen=True)
class PathEvent:
    """Something to say at arc length ``s`` along the path."""

    s: float
    kind: str  # "turn" or "enter"
    angle_deg: float = 0.0
    landmark: str | None = None
    room: int = -1


def room_sequence(grid: NavGrid, dense: np.ndarray) -> list[tuple[float, int]]:
    """(arc length, room index) at the first point of each room the dense path passes through."""
    rc = grid.cell_of(dense)
    rows, cols = grid.shape
    rc[:, 0] = np.clip(rc[:, 0], 0, rows - 1)
    rc[:, 1] = np.clip(rc[:, 1], 0, cols - 1)
    rooms = grid.room_index[rc[:, 0], rc[:, 1]]
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))])
    out: list[tuple[float, int]] = []
    for si, r in zip(s, rooms, strict=True):
        if r >= 0 and (not out or out[-1][1] != r):
            out.append((float(si), int(r)))
    return out


def rooms_crossed(scene: Scene, sequence: list[tuple[float, int]]) -> int:
    """Number of room changes along a room sequence, corridors not counted as rooms."""
    names = [r for _, r in sequence if not scene.rooms[r].is_corridor]
    return sum(1 for a, b in zip(names, names[1:], strict=False) if a != b)


def _corners(waypoints: np.ndarray, scene: Scene, goal: ObjectSpec) -> list[PathEvent]:
    events = []
    seg_len = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg_len)])
    pending = 0.0
    for i in range(1, len(waypoints) - 1):
        a = wrap(yaw_of(waypoints[i + 1] - waypoints[i]) - yaw_of(waypoints[i] - waypoints[i - 1]))
        pending += a
        if i + 1 < len(waypoints) - 1 and seg_len[i] < 1.0:
            continue  # merge a corner with the next one when they are close together
        if abs(math.degrees(pending)) >= TURN_MIN_DEG:
            near = None
            best = LANDMARK_NEAR_M
            for o in scene.objects:
                if o is goal:
                    continue
                d = math.dist(o.position, waypoints[i]) - o.radius
                if d < best:
                    near, best = o.name, d
            events.append(PathEvent(float(s[i]), "turn", math.degrees(pending), near))
        pending = 0.0
    return events


def _turn_words(angle_deg: float, rng: np.random.Generator) -> str:
    side = "left" if angle_deg > 0 else "right"
    if abs(angle_deg) > 150:
        return "turn around"
    if abs(angle_deg) < 60:
        return str(rng.choice([f"bear {side}", f"turn slightly {side}", f"veer {side}"]))
    return str(rng.choice([f"turn {side}", f"take a {side}", f"make a {side}"]))


def describe_path(
    scene: Scene,
    grid: NavGrid,
    dense: np.ndarray,
    waypoints: np.ndarray,
    start_heading: float,
    goal: ObjectSpec,
    rng: np.random.Generator,
) -> str:
    """An R2R-style instruction for the path ``waypoints`` ((K, 2) start, corners, goal), walked
    from ``start_heading``, that ends next to the landmark ``goal``. ``dense`` is the (M, 2) grid
    path (for the rooms passed through)."""
    clauses: list[str] = []
    first_dir = waypoints[1] - waypoints[0] if len(waypoints) > 1 else np.array([0.0, -1.0])
    a = math.degrees(wrap(yaw_of(first_dir) - start_heading))
    if abs(a) > 135:
        clauses.append("turn around")
    elif abs(a) > 45:
        clauses.append(f"turn {'left' if a > 0 else 'right'}")

    seq = room_sequence(grid, dense)
    start_room = scene.rooms[seq[0][1]] if seq else None
    events = _corners(waypoints, scene, goal)
    for s, r in seq[1:]:
        events.append(PathEvent(s, "enter", room=r))
    events.sort(key=lambda e: e.s)
    last_room = seq[-1][1] if seq else -1

    if start_room is not None and len(seq) > 1:
        if start_room.is_corridor:
            clauses.append(str(rng.choice(["walk down the hallway", "follow the hallway"])))
        else:
            verb = rng.choice(["walk out of", "exit", "leave"])
            clauses.append(f"{verb} the {start_room.name} room")
    elif not clauses:
        clauses.append("walk forward")

    middle: list[tuple[int, str]] = []  # (priority, text): lower priority is dropped first
    for e in events:
        if e.kind == "turn":
            words = _turn_words(e.angle_deg, rng)
            if e.landmark:
                prep = rng.choice(["at", "at", "by"])
                middle.append((2, f"{words} {prep} the {e.landmark}"))
            else:
                middle.append((0, words))
        else:
            room = scene.rooms[e.room]
            if room.is_corridor:
                middle.append(
                    (
                        1,
                        str(
                            rng.choice(
                                [
                                    "go down the hallway",
                                    "walk along the hallway",
                                    "go through the hallway",
                                ]
                            )
                        ),
                    )
                )
            elif e.room == last_room:
                verb = rng.choice(["enter", "go into", "walk into"])
                middle.append((3, f"{verb} the {room.name} room"))
            else:
                verb = rng.choice(["walk through", "pass through", "cross"])
                middle.append((1, f"{verb} the {room.name} room"))
    for level in range(3):
        while len(middle) > 5 and any(p == level for p, _ in middle):
            k = max(i for i, (p, _) in enumerate(middle) if p == level)
            middle.pop(k)
    clauses += [t for _, t in middle]
    # drop a plain turn that repeats the previous clause
    clauses = [c for i, c in enumerate(clauses) if i == 0 or c != clauses[i - 1]]
    verb = rng.choice(["stop next to", "stop by", "wait next to", "stop in front of"])
    clauses.append(f"{verb} the {goal.name}")
    return _join(clauses)


def _join(clauses: list[str]) -> str:
    """Sentences of two or three clauses: "A, B and C. D and E."."""
    sentences = []
    i = 0
    n = len(clauses)
    while i < n:
        size = 3 if n - i >= 5 or n - i == 3 else 2
        part = clauses[i : i + size]
        i += size
        text = part[0] if len(part) == 1 else ", ".join(part[:-1]) + " and " + part[-1]
        sentences.append(text[0].upper() + text[1:] + ".")
    return " ".join(sentences)
